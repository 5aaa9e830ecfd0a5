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
4. after the duration it stops everything and reports (`sim.mission.truth`, `sim.mission.report`): the share of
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
(`daemon_rates`). The simulators run with the GCS failsafe on (`FAILSAFE`). Exit status 0 when every daemon
stayed up (and, with `--require-valid F`, the network was valid at least F of the time), 1
otherwise, 2 for bad input.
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
import threading
import time
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path

import numpy as np

from planning.errors import SightlinkError
from sim.mission.draw import draw, write_trace
from sim.mission.plan import Plan, plan_mission
from sim.mission.report import MissionReport, network_verdict, table
from sim.mission.spec import (
    DEFAULT, FAILSAFE, FLEET, LEAD_WALL_S, POLICIES, SENSINGS, START_TIMEOUT_S, STATION_ID, TRANSPORTS, MissionSpec,
    daemon_rates, nmea_rate_hz, rig_yaws, station_limits,
)
from sim.mission.truth import (
    agreement, auction_counts, detection_delays, episodes, quantiles, repair_counts, repair_times, stale_valid,
    truth_timeline, verdict,
)
from sim.mission.watch import Monitor
from sim.mobility import TRACE_STEP_S, Movement
from sim.processes import Processes, free_port

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------- running it
Hook = Callable[["MissionRun"], Awaitable[None] | None]


class MissionRun:
    """The processes of one mission and what it watches; `hooks` get it every quarter second."""

    def __init__(self, spec: MissionSpec, plan: Plan, tmp: Path, say: Callable[[str], None]) -> None:
        self.spec, self.plan, self.tmp, self.say = spec, plan, tmp, say
        from comms.auth import Role, issue, security_table
        self.vehicle_ids = tuple(range(1, spec.vehicles + 1))
        self.unit_ids = tuple(m.node for m in plan.movements)
        # every member its own identity, the roster signed by an authority of this mission
        self.keydir = tmp / "keys"
        roster = issue(FLEET, {**{v: Role.ROVER for v in self.vehicle_ids}, **{u: Role.UNIT for u in self.unit_ids},
                               STATION_ID: Role.GROUND_STATION}, self.keydir)
        self.security = lambda member, role: security_table(self.keydir, member, Role(role))
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        self.processes = Processes(tmp, env=env)
        self.hub = free_port()
        self.t0: float | None = None
        self._t_ref = time.monotonic()
        self._interrupted = asyncio.Event()
        # the fleet's clock (`comms.clock`), in every daemon's configuration: simulated UTC
        from comms.clock import clock_from_table
        self.clock_table = {"speedup": float(spec.speedup), "origin_unix": time.time()}
        self.fleet_clock = clock_from_table(self.clock_table)
        self.monitor = Monitor(roster, self.vehicle_ids, self.sim_time, stamp=self.fleet_clock.stamp_ms)
        self.rates = daemon_rates(spec.speedup, radio=spec.transport != "zenoh")
        self.modules: list[dict] = []
        self.lead_s = LEAD_WALL_S * spec.speedup  # simulated seconds a unit stands before walking
        self.end_s = spec.duration_s  # when the mission ends (simulated seconds; `end_at`)
        self.returncodes: dict[str, int | None] = {}

    def end_at(self, t: float) -> None:
        """End the mission at simulated second `t`, if that is sooner than planned: a hook that
        has seen what it waits for (the report then covers [0, t])."""
        self.end_s = min(self.end_s, max(0.0, t))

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
            from sim.camera import UnitShape

            # the rendered markers' size (sim.camera.UnitShape), so that ranges come out right
            sensing.update(camera=self.cameras[vid], camera_file=self.camera_file, camera_fps=2.0,
                           marker_size_m=UnitShape().marker_size,
                           camera_yaw_deg=list(rig_yaws(spec.cameras)))
        tables = {
            "roster": {"vehicles": list(self.vehicle_ids), "units": list(self.unit_ids)},
            "sensing": sensing,
            "validity": {"period_s": rates["validity_period_s"], "min_gap_s": rates["validity_min_gap_s"],
                         "budget_ms": int(rates["budget_ms"]), "retry_ms": int(rates["retry_ms"]),
                         "valid_within_s": rates["valid_within_s"]},
            "recovery": {"enabled": spec.policy in ("local", "proactive"), "hold_off_s": rates["hold_off_s"],
                         "proactive": spec.policy == "proactive", "lookahead": spec.policy == "proactive",
                         "bid_ms": int(rates["bid_ms"]), "answer_ms": int(rates["answer_ms"]),
                         "plan_time_s": rates["plan_time_s"], "iterations": int(rates["iterations"]),
                         **rates["recovery"]},
            "clock": self.clock_table,
        }
        if spec.radio:
            tables["xbee"] = self._xbee(k)
        zn = self._zenoh_table()
        return config_text(
            vid, FLEET, self.plan.world_ref, address, security=self.security(vid, "rover"), listen=zn["listen"],
            connect=zn["connect"], state_rate_hz=rates["state_rate_hz"], tables=tables, zenoh=spec.zenoh,
            state_directory=str(self.tmp / f"rover{vid}.state"), arrival_tolerance_m=1.0,
            **({"start_timeout_s": 120.0} if spec.ardupilot else {}))

    def _start_station(self) -> None:
        cfg = self.tmp / "gs.toml"
        cfg.write_text(self.station_config())
        self.processes.spawn("gs", ["groundstation.cli", "serve", "--config", str(cfg)], stdout=subprocess.DEVNULL)

    def station_config(self) -> str:
        """gs.toml of the ground-station service."""
        from groundstation.serve import config_text

        spec = self.spec
        return config_text(
            FLEET, self.plan.world_ref, security=self.security(STATION_ID, "ground_station"),
            vehicles=list(self.vehicle_ids),
            units=list(self.unit_ids), station_id=STATION_ID, zenoh={"mode": "peer", **self._zenoh_table()},
            xbee=self._xbee(len(self.vehicle_ids) + len(self.unit_ids)) if spec.radio else None,
            limits=station_limits(spec), clock=self.clock_table)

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

    async def _start_gpsfakes(self, feeds: dict[int, tuple[Path, int]],
                              meanwhile: Awaitable | None = None) -> dict[int, int]:
        """One gpsfake (and its gpsd) per unit: {unit: (NMEA file, epochs)} -> {unit: gpsd port}.
        `meanwhile` (the rovers' start) is awaited while the first gpsfakes come up."""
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
            spawned = time.monotonic()
            if meanwhile is not None:
                await meanwhile
                meanwhile = None
            # a port another gpsd took makes gpsfake exit within about 2 s
            await asyncio.sleep(max(0.0, spawned + 2.5 - time.monotonic()))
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
        from unit.config import config_text

        spec = self.spec
        return config_text(
            unit, FLEET, self.plan.world_ref, security=self.security(unit, "unit"), gpsd_port=gpsd_port,
            beacon_rate_hz=self.rates["beacon_rate_hz"], fix_timeout_s=max(1.0, 3.0 / spec.speedup),
            zenoh=self._zenoh_table() if spec.zenoh else None,
            xbee=self._xbee(len(self.vehicle_ids) + k) if spec.radio else None, clock=self.clock_table)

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
        from comms.xbee_transport import Fragments, Role, decode_air, key_of

        keys = FleetKeys(FLEET)
        path = self.tmp / "radio.tap"
        offset, rest = 0, b""
        fragments = Fragments()  # the tap holds what went on air: a signed frame is often two packets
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
                    at, sender, payload = line.split()
                    data = bytes.fromhex(payload.decode())
                    at_s = float(at)
                except ValueError:
                    continue
                self.monitor.count("xbee", len(data))
                if decode and Fragments.is_fragment(data):
                    data = fragments.add(sender, data, at_s)
                    if data is None:
                        continue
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

    async def _start_fleet(self) -> None:
        """The vehicle simulators and their rover daemons, until every vehicle's state is heard."""
        addresses = [self._start_vehicle(k, v) for k, v in enumerate(self.vehicle_ids)]
        for k, (v, a) in enumerate(zip(self.vehicle_ids, addresses)):
            self._start_rover(k, v, a)
        self.say(f"started {len(addresses)} vehicle simulators and {len(addresses)} rover daemons; "
                 f"waiting for their states")
        await self._wait(lambda: self._reporting(self.monitor.records.states, "vehicle_id", self.vehicle_ids),
                         "vehicle states", START_TIMEOUT_S * (4 if self.spec.ardupilot else 1))

    async def run(self, hooks: Sequence[Hook] = ()) -> None:
        from comms.transport import FleetKeys
        from comms.zenoh_transport import ZenohSettings, ZenohTransport

        spec, say = self.spec, self.say
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        # end cleanly on a signal: every process stopped, then exit 130 (only the main thread can
        # take signals: a campaign's worker thread leaves them to its process)
        signals = (signal.SIGINT, signal.SIGTERM) if threading.current_thread() is threading.main_thread() else ()
        for sig in signals:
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
            feeds = {m.node: self._nmea(m) for m in self.plan.movements}
            # the gpsd feeds first: their lead (the units standing) runs while the rovers start
            ports = await self._start_gpsfakes(feeds, meanwhile=self._start_fleet())
            for k, m in enumerate(self.plan.movements):
                tasks.append(asyncio.create_task(self._gpsd_clock(m.node, ports[m.node], stop)))
                self._start_unit(k, m.node, ports[m.node])
            if self.unit_ids:
                say(f"started {len(self.unit_ids)} gpsd feeds and unit daemons; waiting for their beacons")
                await self._wait(lambda: self._reporting([b for b in self.monitor.records.beacons if b[1].fix],
                                                         "unit_id", self.unit_ids), "unit beacons", START_TIMEOUT_S)
            # the service last: units missing while their daemons start must not look like strays
            self._start_station()
            await self._wait_station(transport, keys)
            t0 = self._walking_starts()
            await asyncio.sleep(max(0.0, t0 - time.monotonic()))
            self._start_clock(t0)
            say(f"fleet up: {spec.duration_s:g} s simulated at {spec.speedup:g}x "
                f"(about {spec.duration_s / spec.speedup:.0f} s)")
            await self._watch(hooks)
        finally:
            stop.set()
            for sig in signals:
                loop.remove_signal_handler(sig)
            # the service first: members going away one by one must not set off its decisions;
            # the simulators (and the radio) last: a stopping rover holds its vehicle through them
            self.processes.stop(("gs", ("unit", "gpsfake", "rover"), ("sim", "radio")))
            self.returncodes = {name: p.returncode for name, p in self.processes.procs}
            await asyncio.gather(*tasks, return_exceptions=True)
            await transport.close()

    async def _wait_station(self, transport, keys) -> None:
        """Until the ground-station service answers a status request: the mission's clock starts
        with every member up, the service included."""
        from comms.station import StationError, ask_status

        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            self._check_interrupt()
            try:
                await ask_status(transport, keys, STATION_ID, self.monitor.roster, timeout=1.0)
                return
            except StationError:
                pass
            if "gs" in self.processes.died():
                raise SightlinkError(f"gs exited early: {self.processes.log_tail('gs')}")
            if time.monotonic() > deadline:
                raise SightlinkError(f"the ground-station service did not answer within {START_TIMEOUT_S:.0f} s")
            self.processes.sample()
            await asyncio.sleep(0.2)

    def _walking_starts(self) -> float:
        """When the units start to walk (monotonic): their gpsd clocks reach lead_s; now at the earliest."""
        now = time.monotonic()
        when = [w + (self.lead_s - s) / self.spec.speedup for w, s in
                (c[-1] for c in self.monitor.records.clocks.values() if c)]
        return max(now, float(np.median(when))) if when else now

    async def _start_cameras(self, stop: asyncio.Event, tasks: list) -> dict[int, list[str]]:
        from sim.camera_feed import CameraFeeds

        feeds = CameraFeeds(self.plan.world, self.monitor.records, self.truth_units_now)
        tasks.append(asyncio.create_task(feeds.serve(stop)))
        self.camera_file = feeds.write_camera_file(str(self.tmp / "camera.yaml"))
        self.feeds = feeds
        return await feeds.urls(self.vehicle_ids, rig_yaws(self.spec.cameras))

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
        say = self.say
        last_say = -math.inf
        while self.sim_time() < self.end_s:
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

    def _events(self) -> dict[str, int]:
        """Repair events tried and handed to the ground station, from the rovers' decisions, or (a
        radio-only fleet, whose decisions do not fit a radio frame) from the auction awards."""
        from comms.messages import AuctionAward

        rec = self.monitor.records
        if rec.repairs or self.spec.zenoh:
            counts = repair_counts(d for t, _, d in rec.repairs if t >= 0)
        else:
            awards = [(t, m.auctioneer, m.event, m.kind.name.lower(), m.winner) for t, _, m in rec.auction
                      if isinstance(m, AuctionAward) and t >= 0]
            counts = auction_counts(awards, [])
        return {"tried": counts["tried"], "to_ground_station": counts["to_ground_station"]}

    def _drive_rows(self, runs: dict) -> list[tuple]:
        """(vehicle, unit, start, end, outcome) of every repair drive: the rovers' moves
        (`outcomes.drives_from`; on a radio-only fleet an award's winner's next order run) and the
        drives of the ground station's placements."""
        from comms.messages import AuctionAward, AwardKind, ProgressStatus
        from sim.mission import outcomes

        rec = self.monitor.records
        arrived = [(t, m.vehicle_id) for t, _, m in rec.progress if m.status == ProgressStatus.ARRIVED]

        def drive_after(vehicle: int, t: float, unit: int | None, rows: list, placement: bool = False) -> None:
            """The vehicle's first order run that starts at or after t (its drive for an order sent at t)."""
            run = next(((a, e) for a, e in runs.get(vehicle, ()) if a >= t - 1.0 and e is not None), None)
            if run is not None:
                ok = any(v == vehicle and abs(x - run[1]) <= 2.0 for x, v in arrived)
                rows.append((vehicle, unit, run[0], run[1], "arrived" if ok else "ended", placement))

        # the ground station's placements: each ordered vehicle's drive, judged by the event's first unit
        placed: list = []
        for t, d in rec.decisions:
            event_units = (d.get("event") or {}).get("units") or [(d.get("event") or {}).get("unit")]
            for o in d.get("orders", []):
                if t >= 0 and o.get("status") == "accepted":
                    drive_after(int(o["vehicle"]), t - 2.0, event_units[0], placed, placement=True)
        if rec.repairs or self.spec.zenoh:
            return sorted(outcomes.drives_from([(t, w, d) for t, w, d in rec.repairs if t >= 0], runs) + placed,
                          key=lambda r: r[3])
        first: dict[tuple[int, int], tuple[float, int, int]] = {}
        for t, _, m in sorted(rec.auction, key=lambda r: r[0]):
            if isinstance(m, AuctionAward) and m.kind == AwardKind.AWARDED and t >= 0:
                first.setdefault((m.auctioneer, m.event), (t, m.winner, m.unit))
        rows = placed
        for t, winner, unit in sorted(first.values()):
            drive_after(winner, t, unit, rows)
        return sorted(rows, key=lambda r: r[3])

    def report(self, wall_s: float, required_valid: float | None = None) -> MissionReport:
        from sim.mission import outcomes

        spec, rec = self.spec, self.monitor.records
        world, n, end = self.plan.world, len(self.vehicle_ids), self.end_s
        times = np.arange(0.0, end + 1e-9, TRACE_STEP_S)
        trace = self.trace(times)
        truth = truth_timeline(world, times, trace[:, :n], trace[:, n:], self.unit_ids, spec.range_m)
        reps = [(t, who, bool(r.valid)) for t, who, r in rec.reports if t >= 0]
        fleet = verdict(times, [(t, w, bool(r.valid)) for t, w, r in rec.reports])  # with those before 0
        events = episodes(times, truth.valid)
        stale = stale_valid(times, truth.valid, reps, self.vehicle_ids)
        judged = sum(int(np.isfinite(verdict(times, reps, [v])).sum()) for v in self.vehicle_ids)
        runs = outcomes.order_runs((t, s.vehicle_id, s.order_id) for t, s in rec.states)
        drives = outcomes.judge_drives(world, truth, trace[:, :n], trace[:, n:], self.vehicle_ids, self.unit_ids,
                                       self._drive_rows(runs), spec.range_m)
        placements = [(t, d) for t, d in rec.decisions if t >= 0]
        eps = outcomes.disconnection_episodes(world, truth, trace[:, :n], self.vehicle_ids, reps,
                                              [(t, w, d) for t, w, d in rec.repairs if t >= 0], placements, drives,
                                              spec.range_m)
        outages = outcomes.unit_outages(truth, self.unit_ids)
        problems = []
        killed = self.processes.killed
        for name, code in self.returncodes.items():
            if name in killed or name.startswith("gpsfake"):
                continue
            if code not in (0, None):
                problems.append(f"{name} exited with status {code}: {self.processes.log_tail(name)}")
        daemons = [u.to_json() for u in self.processes.usage(("radio", "sim", "rover", "unit", "gs"))]
        self.say("judging the bound: Algorithm 6 at the units' true positions, once a simulated second")
        repairs = {**self._events(), "drives": len(drives), "succeeded": sum(d.succeeded for d in drives),
                   "drive_outcomes": outcomes.drive_outcomes(drives),
                   "placements": sum(1 for _, d in placements if any(o.get("status") == "accepted"
                                                                      for o in d.get("orders", [])))}
        return MissionReport(
            world=world.name, seed=spec.seed, duration_s=end, vehicles=n,
            units=len(self.unit_ids), transport=spec.transport, sensing=spec.sensing, policy=spec.policy,
            range=spec.range_m, valid_fraction=float(np.mean(truth.valid)),
            bound=outcomes.bound(world, times, trace[:, n:], n, spec.range_m, seed=spec.seed),
            network=network_verdict(truth.valid),
            protocol_agreement=agreement(truth.valid, fleet), disconnections=len(events),
            stale_valid={"instants": sum(stale.values()), "judged": judged, "by_rover": stale},
            episodes=[e.to_json() for e in eps],
            detection_delay_s=quantiles(detection_delays(events, reps)),
            repair_time_s=quantiles(repair_times(events)), repairs=repairs,
            unit_outages={"count": len(outages), "ended": sum(1 for *_, e in outages if e is not None),
                          # still open, but begun less than the restore target before the end: too young to judge
                          "young": sum(1 for _, s, e in outages if e is None and end - s < RESTORE_TARGET_S)},
            messages={k: {"count": c, "bytes": b} for k, (c, b) in sorted(rec.messages.items())},
            daemons=daemons, daemons_ok=not problems, required_valid=required_valid, wall_s=wall_s,
            problems=tuple(problems), truth=truth, fleet=fleet, trace=trace, records=rec,
            vehicle_ids=self.vehicle_ids, unit_ids=self.unit_ids, drives=tuple(drives))


#: the restore time a repair is judged by (issue 19's target, simulated seconds)
RESTORE_TARGET_S = 15.0

#: the NMEA feeds' first instant (any fixed date: only differences matter)
NMEA_START = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)


def run_mission(spec: MissionSpec, *, movements: Sequence[Movement] | None = None, starts: np.ndarray | None = None,
                hooks: Sequence[Hook] = (), say: Callable[[str], None] = lambda m: None, keep: str | None = None,
                required_valid: float | None = None) -> MissionReport:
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
        report = run.report(time.monotonic() - t_start, required_valid)
    return report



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
                   help="random_waypoint, nomadic (default) or a BonnMotion FILE.movements.gz (or .movements)")
    p.add_argument("--transport", choices=TRANSPORTS, default=DEFAULT["transport"], help="default zenoh")
    p.add_argument("--sensing", choices=SENSINGS, default=DEFAULT["sensing"],
                   help="geometry (line of sight from positions, default) or camera (rendered frames)")
    p.add_argument("--loss", type=float, default=DEFAULT["loss"], help="radio loss rate (xbee, both)")
    p.add_argument("--range", type=float, default=DEFAULT["range"], metavar="M",
                   help="line-of-sight range in metres (default 60; 0 = unlimited)")
    p.add_argument("--policy", choices=POLICIES, default=None,
                   help="who repairs: none, local (the rovers' auction, the ground station when none can help), "
                        "central (the ground station re-places the fleet whenever it is invalid) or proactive "
                        "(local, and rovers also move before a unit leaves sight; the default)")
    p.add_argument("--cameras", type=int, default=1,
                   help="cameras per rover with --sensing camera, spread evenly from the heading (default 1)")
    p.add_argument("--no-repair", action="store_true", help="the same as --policy none")
    p.add_argument("--require-valid", type=float, default=None, metavar="F",
                   help="exit status 1 when the network was valid less than this share of the time (0..1)")
    p.add_argument("--ardupilot", metavar="BIN", help="real ArduPilot Rover SITL binary instead of the simulator")
    p.add_argument("--ardupilot-defaults", metavar="PARM",
                   help="its defaults file (default: Tools/autotest/default_params/rover.parm beside BIN)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="picture: trajectories and the validity timeline")
    p.add_argument("--record", metavar="FILE.mcap",
                   help="recording for Foxglove: its 3D, Map and Log panels, and the raw channels")
    p.add_argument("--foxglove", type=int, metavar="PORT",
                   help="serve a live Foxglove view of the mission on ws://HOST:PORT while it runs")
    p.add_argument("--foxglove-host", default="127.0.0.1", metavar="HOST",
                   help="address of the live view (default 127.0.0.1, loopback only)")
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
    if args.no_repair and args.policy not in (None, "none"):
        raise SightlinkError(f"--no-repair contradicts --policy {args.policy}")
    policy = "none" if args.no_repair else args.policy or MissionSpec.policy
    required = args.require_valid
    if required is not None and not (math.isfinite(required) and 0 <= required <= 1):
        raise SightlinkError("--require-valid must be a share in [0, 1]")
    spec = MissionSpec(world=args.world, duration_s=args.duration, speedup=args.speedup, seed=args.seed,
                       vehicles=args.vehicles, units=args.units, mobility=args.mobility, transport=args.transport,
                       sensing=args.sensing, loss=args.loss, range_m=None if args.range == 0 else args.range,
                       policy=policy, cameras=args.cameras, ardupilot=args.ardupilot, ardupilot_defaults=defaults)
    if args.range < 0 or not math.isfinite(args.range):
        raise SightlinkError("--range must be >= 0 (0 = unlimited)")

    def say(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    if args.foxglove is not None and not 0 < args.foxglove < 65536:
        raise SightlinkError(f"--foxglove must be a TCP port in 1..65535, got {args.foxglove}")
    # the daemons' logs for the recording and the live view; the live view itself
    hooks, logs, live = [], None, None
    if args.record or args.foxglove is not None:
        from groundstation.fleetview import require_sdk
        from sim.mission_live import DaemonLogs

        require_sdk()  # now, not after the mission

        logs = DaemonLogs()
        hooks.append(logs)
    if args.foxglove is not None:
        from planning.loaders import load_world
        from sim.mission_live import LiveView

        live = LiveView(load_world(spec.world), args.foxglove, args.foxglove_host, spec.range_m, logs)
        hooks.append(live)
        say(f"live Foxglove view on ws://{args.foxglove_host}:{args.foxglove}")
    try:
        report = run_mission(spec, say=say, keep=args.keep, required_valid=required, hooks=hooks)
    finally:
        if live is not None:
            live.close()
    if args.trace:
        write_trace(args.trace, report)
    if args.plot:
        from planning.loaders import load_world

        draw(args.plot, load_world(spec.world), report)
    if args.record:
        from sim.mission_record import write_mcap

        write_mcap(args.record, report, logs=logs.records() if logs is not None else ())
    if args.json:
        print(json.dumps(report.to_json()))
    else:
        print(table(report))
    return 0 if report.daemons_ok and report.meets_required else 1
