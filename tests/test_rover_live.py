"""The rover daemon's live network: sensing, the validity protocol and local recovery.

Pure pieces first (the path thinning that turns a car-like path into an order, the fleet's
picture), then real processes: three vehicle simulators and three `sightlink-rover` daemons
joined over Zenoh on loopback, with units announced by signed beacons from this process. A
unit walks behind the obstacle: every rover's published validity turns invalid, exactly one
rover drives (a self-issued order, checked like any other), and validity comes back.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from comms.auth import Role, Signer, Verifier, fleet_key
from comms.codec import Rejection
from comms.messages import AuctionAward, AuctionCall, AwardKind, UnitBeacon, ValidityReport, VehicleState
from comms.protocol import Roster
from comms.station import open_json
from comms.transport import FleetKeys
from comms.xbee_transport import XBeeConfig, XBeeTransport
from comms.zenoh_transport import ZenohSettings, ZenohTransport
from planning.visibility import visible
from planning.loaders import load_world
from rover.config import config_text
from rover.network import FleetPicture
from rover.recovery import thin_path
from sim.radio import RadioConfig, RadioThread

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "sitl"))  # backends: the simulator or real ArduPilot SITL
from helpers import free_port  # noqa: E402
WORLD = "field"  # 100 m square, one concave obstacle within (36..70, 30..68)
FIELD = load_world(WORLD)
FLEET = "live"


# --------------------------------------------------------------------------- pure pieces
@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=2, max_size=60, unique=True),
       st.floats(0.5, 10), st.integers(2, 64))
def test_thinned_waypoints_lie_on_the_path_and_end_at_its_end(points, spacing, most):
    poses = np.array([(x, y, 0.0) for x, y in points])
    length = float(np.hypot(*np.diff(poses[:, :2], axis=0).T).sum())
    out = thin_path(poses, spacing, most)
    if length == 0:
        assert out == []
        return
    assert 1 <= len(out) <= most
    assert out[-1] == tuple(poses[-1, :2])
    samples = {tuple(p) for p in poses[:, :2].tolist()}
    assert all(p in samples for p in out)  # waypoints are samples of the path: no new corners
    # along the path, in order
    index = [next(i for i, p in enumerate(poses[:, :2].tolist()) if tuple(p) == w) for w in out[:-1]]
    assert index == sorted(index)


def test_a_dense_path_is_thinned_to_the_spacing():
    t = np.linspace(0, 1, 401)
    poses = np.stack([100 * t, np.zeros_like(t), np.zeros_like(t)], axis=1)  # 100 m, a sample every 0.25 m
    out = thin_path(poses, 2.0, 64)
    gaps = np.diff([0.0] + [p[0] for p in out])
    assert len(out) == 50 and np.allclose(gaps, 2.0)
    assert len(thin_path(poses, 1.0, 20)) == 20  # too many: spread further apart


def test_the_picture_keeps_positions_and_forgets_what_a_vehicle_no_longer_knows():
    pic = FleetPicture.empty()
    pic.heard_state(VehicleState(2, 5.0, 6.0, 90.0, position_age_s=0.5), now=10.0)
    assert pic.vehicles[2].heard_s == pytest.approx(9.5) and pic.yaw_deg[2] == 90.0
    pic.heard_state(VehicleState(2, None, None), now=11.0)
    assert 2 not in pic.vehicles
    pic.heard_beacon(UnitBeacon(10, 1.0, 2.0, fix=1), now=3.0)
    pic.heard_beacon(UnitBeacon(10, 0.0, 0.0, fix=0), now=4.0)  # no fix: the last position stays
    assert (pic.units[10].x, pic.units[10].heard_s) == (1.0, 3.0)


# --------------------------------------------------------------------------- real processes
ROVERS = {1: (10.0, 10.0), 2: (10.0, 50.0), 3: (50.0, 10.0)}
UNITS = {10: (20.0, 20.0), 11: (80.0, 20.0)}
HIDDEN = (74.0, 70.0)  # behind the obstacle from every rover's start


def test_the_scenario_is_what_the_test_says():
    starts = np.array(list(ROVERS.values()))
    seen = visible(FIELD, starts, np.array(list(UNITS.values()) + [HIDDEN]))
    assert seen[:, 0].all() and seen[2, 1] and not seen[:, 2].any()


class Fleet:
    """Three simulators and three rover daemons over Zenoh, or over XBee radios (`ports`) only."""

    def __init__(self, tmp: Path, repair: bool = True, ports: list[str] | None = None, units=UNITS,
                 backend: str = "sim", zenoh: bool | None = None) -> None:
        self.tmp = tmp
        self.units = dict(units)
        self.vehicles = []
        self.master = os.urandom(32)
        self.key_file = tmp / "master.key"
        self.key_file.write_text(self.master.hex())
        self.key_file.chmod(0o600)
        self.procs: dict[str, subprocess.Popen] = {}
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        addresses = {}
        for v, xy in ROVERS.items():
            lat, lon = FIELD.to_geo([xy])[0]
            if backend == "ardupilot":  # real ArduPilot Rover SITL (tests/sitl/backends.py)
                from backends import start_vehicle, wait_ready_to_arm

                handle = start_vehicle("ardupilot", home=(float(lat), float(lon)), speedup=4.0, instance=v,
                                       params={"SYSID_THISMAV": v})
                self.vehicles.append(handle)
                wait_ready_to_arm(handle.observer_address, timeout=180)
                addresses[v] = handle.address
            else:
                sim = self._spawn(f"sim{v}", ["sim.cli", "vehicle", "--home",
                                              f"{lat:.9f},{lon:.9f},{FIELD.origin.alt}", "--listen",
                                              "tcp:127.0.0.1:0", "--speedup", "4", "--sysid", str(v),
                                              "--wp-radius", "0.5"], env, stdout=True)
                line = sim.stdout.readline().split()
                assert line and line[0] == "listening", self.log(f"sim{v}")
                addresses[v] = line[-1]
        # Zenoh's ports are picked once the vehicles hold theirs
        self.port = free_port()
        zports = {v: free_port() for v in ROVERS}
        for v in ROVERS:
            connect = [f"tcp/127.0.0.1:{self.port}"] + [f"tcp/127.0.0.1:{zports[w]}" for w in ROVERS if w < v]
            cfg = tmp / f"rover{v}.toml"
            radio = {"xbee": {"port": ports[v - 1]}} if ports else {}
            cfg.write_text(config_text(
                v, FLEET, WORLD, addresses[v], key_file=str(self.key_file), listen=[f"tcp/127.0.0.1:{zports[v]}"],
                connect=connect, state_rate_hz=4.0, arrival_tolerance_m=1.0,
                zenoh=not ports if zenoh is None else zenoh,
                tables={**radio, "roster": {"vehicles": list(ROVERS), "units": list(self.units)},
                        "sensing": {"period_s": 0.25},
                        "validity": {"period_s": 1.0, "min_gap_s": 0.2},
                        # ArduPilot's rover orbits a waypoint closer than it can turn: wider
                        # turns, waypoints further apart
                        "recovery": {"enabled": repair, "plan_time_s": 0.8,
                                     **({"turning_radius_m": 3.0, "waypoint_spacing_m": 4.0}
                                        if backend == "ardupilot" else {"turning_radius_m": 2.0})}}))
            self._spawn(f"rover{v}", ["rover.daemon", "-v", "--config", str(cfg)], env)

    def _spawn(self, name, argv, env, stdout=False) -> subprocess.Popen:
        with open(self.tmp / f"{name}.log", "w") as log:
            proc = subprocess.Popen([sys.executable, "-m", *argv], cwd=REPO, env=env, stderr=log, text=True,
                                    stdout=subprocess.PIPE if stdout else subprocess.DEVNULL)
        self.procs[name] = proc
        return proc

    def run(self, scenario) -> None:
        """Run the coroutine `scenario`, stop every process, and check that none crashed."""
        try:
            asyncio.run(scenario)
        finally:
            logs = self.stop()
        for name, text in logs.items():
            assert "Traceback" not in text, f"{name}:\n{text}"

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()[-3000:]

    def stop(self) -> dict[str, str]:
        for group in ("rover", "sim"):
            for name, p in self.procs.items():
                if name.startswith(group) and p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for name, p in self.procs.items():
                if name.startswith(group):
                    try:
                        p.wait(timeout=15)
                    except subprocess.TimeoutExpired:
                        p.kill()
                        p.wait()
        for handle in self.vehicles:
            handle.stop()
        return {name: self.log(name) for name in self.procs}


class Watch:
    """What the fleet publishes, as the ground station hears it."""

    def __init__(self, master: bytes, units=UNITS) -> None:
        self.key = fleet_key(master)
        self.keys = FleetKeys(FLEET)
        self.roster = Roster(tuple(ROVERS), tuple(units))
        self.states: dict[int, VehicleState] = {}
        self.track: dict[int, list[tuple[float, float]]] = {v: [] for v in ROVERS}
        self.reports: dict[int, tuple[float, ValidityReport]] = {}
        self.decisions: list[dict] = []
        self.awards: list[AuctionAward] = []
        self.calls: list[AuctionCall] = []
        self.history: list[tuple[float, int, ValidityReport]] = []
        self._verifiers = {name: Verifier(self.key) for name in ("state", "report", "news")}

    def on_state(self, _key: str, payload: bytes) -> None:
        frame = self._verifiers["state"].decode(payload)
        if not isinstance(frame, Rejection) and isinstance(frame.message, VehicleState):
            s = frame.message
            self.states[s.vehicle_id] = s
            if s.x is not None:
                self.track[s.vehicle_id].append((s.x, s.y))

    def on_report(self, _key: str, payload: bytes) -> None:
        frame = self._verifiers["report"].decode(payload)
        if not isinstance(frame, Rejection) and isinstance(frame.message, ValidityReport):
            self.reports[frame.sender] = (time.monotonic(), frame.message)
            self.history.append((time.monotonic(), frame.sender, frame.message))

    def on_news(self, _key: str, payload: bytes) -> None:
        frame = self._verifiers["news"].decode(payload)
        if not isinstance(frame, Rejection) and isinstance(frame.message, AuctionAward):
            self.awards.append(frame.message)
        elif not isinstance(frame, Rejection) and isinstance(frame.message, AuctionCall):
            self.calls.append(frame.message)

    def on_repair(self, _key: str, payload: bytes) -> None:
        self.decisions.append(open_json(self.key, payload, role=Role.ROVER)[0])

    def all_say(self, valid: bool, missing: set[int], since: float, rovers=tuple(ROVERS)) -> bool:
        fresh = [r for v, (t, r) in self.reports.items() if t > since and v in rovers]
        return len(fresh) == len(rovers) and all(
            r.valid == valid and self.roster.ids(r.missing) == missing for r in fresh)


@pytest.mark.slow
@pytest.mark.parametrize("network, backend", [("zenoh", "sim"), ("xbee", "sim"), ("both", "sim"),
                                              ("zenoh", "ardupilot")])
def test_a_unit_walks_out_of_sight_one_rover_drives_and_validity_returns(tmp_path, network, backend):
    """Over XBee every frame goes through the emulator (all modules in reach; 5 % of
    transmissions lost); the repair decisions (JSON, Zenoh only) are not heard there, the
    awards and the movements are. With both, the rovers speak over Zenoh and the radios at once
    (each frame handled once) and this process listens over Zenoh. The ArduPilot case drives
    real Rover SITL vehicles."""
    if backend == "ardupilot":
        from backends import ardupilot_skip_reason

        if (reason := ardupilot_skip_reason()) is not None:
            pytest.skip(reason)
    with contextlib.ExitStack() as stack:
        radio = None
        if network in ("xbee", "both"):
            radio = stack.enter_context(RadioThread(RadioConfig(modules=len(ROVERS) + 1, loss=0.05, seed=1)))
        fleet = Fleet(tmp_path, ports=radio.ports if radio else None, backend=backend, zenoh=network != "xbee")
        watch = _repair_scenario(fleet, radio if network == "xbee" else None)
    from comms.messages import Link
    links = {Link.ZENOH} if network == "zenoh" else {Link.XBEE} if network == "xbee" else {Link.ZENOH, Link.XBEE}
    for v in ROVERS:  # each rover says which networks it is on
        assert {bit for bit in (Link.ZENOH, Link.XBEE) if bit in watch.states[v].links} == links


class Ground:
    """This process as the ground station and the units: listens to the fleet, beacons the units."""

    def __init__(self, fleet: Fleet, radio=None) -> None:
        self.fleet, self.radio = fleet, radio
        self.watch = Watch(fleet.master, fleet.units)
        self.units = dict(fleet.units)
        self.killed: set[str] = set()

    @contextlib.asynccontextmanager
    async def running(self):
        w = self.watch
        transport = (XBeeTransport(XBeeConfig(port=self.radio.ports[-1]), w.keys) if self.radio else
                     ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{self.fleet.port}",))))
        async with transport:
            transport.subscribe(w.keys.state(), w.on_state)
            transport.subscribe(w.keys.validity_report(), w.on_report)
            transport.subscribe(w.keys.auction_news(), w.on_news)
            if self.radio is None:
                transport.subscribe(w.keys.repair(), w.on_repair)
            signers = {u: Signer(w.key, u) for u in self.units}

            async def beacons() -> None:
                while True:
                    for u, (x, y) in self.units.items():
                        await transport.publish(w.keys.beacon(u), signers[u].seal(UnitBeacon(u, x, y, fix=1)))
                    await asyncio.sleep(0.25)

            task = asyncio.create_task(beacons())
            try:
                yield
            finally:
                task.cancel()

    async def until_valid(self, timeout: float = 60.0) -> None:
        """Until every rover has said, since now, that the network is valid."""
        t0 = time.monotonic()
        await self.until(lambda: self.watch.all_say(True, set(), t0), timeout, "the fleet never said valid")

    async def until(self, what, timeout: float, why: str) -> None:
        w, deadline = self.watch, time.monotonic() + timeout
        while not what():
            for name, p in self.fleet.procs.items():
                assert name in self.killed or p.poll() is None, f"{name} exited: {self.fleet.log(name)}"
            if time.monotonic() > deadline:
                raise AssertionError(f"{why}: reports {[(v, r.valid, w.roster.ids(r.missing)) for v, (_, r) in w.reports.items()]}, awards {w.awards}, decisions {w.decisions}")
            await asyncio.sleep(0.05)


def _repair_scenario(fleet: Fleet, radio) -> Watch:
    ground = Ground(fleet, radio)
    watch, units, until = ground.watch, ground.units, ground.until

    async def run() -> None:
        async with ground.running():
            await ground.until_valid()
            # the states carry what each rover sees, by geometry from the beacons
            await until(lambda: 3 in watch.states and 1 in watch.states and set(watch.states[3].seen_units) == {10, 11}
                        and set(watch.states[1].seen_vehicles) == {2, 3},
                        5, f"the states do not carry what the rovers see: {watch.states}")
            starts = {v: watch.track[v][-1] for v in ROVERS}
            t1 = time.monotonic()
            units[11] = HIDDEN
            await until(lambda: any(t > t1 and watch.roster.ids(r.missing) == {11} for t, _, r in watch.history), 20,
                        "the fleet never said unit 11 is missing")
            await until(lambda: any(math.dist(starts[v], watch.track[v][-1]) > 1.0 for v in ROVERS), 40,
                        "nobody moved")
            t2 = time.monotonic()
            await until(lambda: watch.all_say(True, set(), t2), 90, "validity never came back")
            moved = {v for v in ROVERS if math.dist(starts[v], watch.track[v][-1]) > 1.0}
            winners = {a.winner for a in watch.awards if a.kind == AwardKind.AWARDED}
            # this process's own radio can miss the award's broadcast on the lossy emulator (with a CPU
            # hog beside the suite it heard none); an award it did hear must name the one that moved
            assert len(moved) == 1 and (moved == winners or (radio is not None and not winners)), \
                (moved, watch.awards)
            (winner,) = moved
            assert not [a for a in watch.awards if a.kind != AwardKind.AWARDED], watch.awards  # nothing at start
            assert visible(FIELD, np.array([watch.track[winner][-1]]), np.array([HIDDEN]))[0, 0]  # it sees the unit
            if radio is None:  # the decisions, with the path and the outcome, come over Zenoh
                await until(lambda: any("outcome" in d for d in watch.decisions if d.get("kind") == "move"), 60,
                            "the move never ended")
                moves = [d for d in watch.decisions if d.get("kind") == "move"]
                assert [d["winner"] for d in moves] == [winner] and moves[0]["outcome"] == "arrived", watch.decisions
                assert len(moves[0]["path"]) >= 1

    fleet.run(run())
    return watch


# three rovers in a column 40 m apart and a radio of 45 m: 1 reaches 2, 2 reaches 3, 1 not 3
COLUMN = {1: (10.0, 10.0), 2: (10.0, 50.0), 3: (10.0, 90.0)}
FAR_UNIT = (60.0, 95.0)  # 50 m from rover 3, beyond the 45 m range: a short drive east brings it back


@pytest.mark.slow
def test_on_a_line_of_sight_radio_the_auction_reaches_past_the_auctioneers_neighbours(tmp_path):
    """Rover 1 runs the auction, but only rover 3 can repair the unit, two hops away: rover 2
    passes the call and the award on to 3, and 3's bid and answer back to 1."""
    from comms.protocol import Decision
    from rover.config import load_config
    from rover.drops import Drops
    from rover.recovery import LocalRecovery

    ranged = dict(sight_range=45.0)
    xy = np.array(list(COLUMN.values()))
    assert visible(FIELD, xy, xy, **ranged)[0, 1] and not visible(FIELD, xy, xy, **ranged)[0, 2]
    assert not visible(FIELD, xy, np.array([FAR_UNIT]), **ranged).any()
    key_file = tmp_path / "master.key"
    key_file.write_text(os.urandom(32).hex())
    key_file.chmod(0o600)
    roster = {"vehicles": list(COLUMN), "units": [10]}
    radio_cfg = RadioConfig(modules=3, world=FIELD, range=45.0, at={k: p for k, p in enumerate(COLUMN.values())},
                            seed=3)
    driven: dict[int, list] = {v: [] for v in COLUMN}
    outcomes: list[dict] = []

    async def run(ports) -> None:
        async with contextlib.AsyncExitStack() as stack:
            rovers = {}
            for k, v in enumerate(COLUMN):
                path = tmp_path / f"rover{v}.toml"
                path.write_text(config_text(
                    v, FLEET, WORLD, "tcp:127.0.0.1:9", key_file=str(key_file), zenoh=False,
                    tables={"xbee": {"port": ports[k]}, "roster": roster,
                            "sensing": {"range_m": 45.0, "max_age_s": 2.0, "period_s": 0.25},
                            "validity": {"period_s": 0.5},
                            "recovery": {"plan_time_s": 0.8, "turning_radius_m": 2.0}}))
                config = load_config(path)
                transport = await stack.enter_async_context(XBeeTransport(config.xbee, FleetKeys(FLEET)))
                picture = FleetPicture.empty()
                x, y = COLUMN[v]
                rec = LocalRecovery(config, FIELD, transport, picture, lambda x=x, y=y: (x, y, 0.0),
                                    lambda order, v=v: driven[v].append(order), lambda: False, Drops())
                publish = rec._decide  # what it publishes goes over Zenoh, absent here: keep a copy
                rec._decide = lambda d, publish=publish: (outcomes.append(d), publish(d))
                stack.callback(rec.close)
                rovers[v] = (rec, rec.start())
            t0 = time.monotonic()
            while time.monotonic() - t0 < 30 and not any(driven.values()):
                now = time.monotonic()
                for v, (rec, _) in rovers.items():  # every rover's picture: the column and the unit
                    for w, (x, y) in COLUMN.items():
                        if w != v:
                            rec.picture.heard_state(VehicleState(w, x, y, 0.0, position_age_s=0.0), now)
                    rec.picture.heard_beacon(UnitBeacon(10, *FAR_UNIT, fix=1), now)
                    rec.picture.first_heard[10] = now - 100.0
                if now - t0 > rovers[1][0].settle_s:  # rover 1's round: unit 10 seen by nobody
                    rovers[1][0].on_decision(Decision(1, 1, False, frozenset(COLUMN), (), (10,), 0, 0, 0.0))
                await asyncio.sleep(0.5)
            for rec, tasks in rovers.values():
                for task in tasks:
                    task.cancel()

    with RadioThread(radio_cfg) as radio:
        asyncio.run(run(radio.ports))
    awarded = [d for d in outcomes if d.get("kind") == "awarded"]
    assert driven[3] and not driven[1] and not driven[2], (driven, outcomes)
    assert awarded and awarded[0]["winner"] == 3 and set(awarded[0]["bids"]) == {"1", "2", "3"}, outcomes


@pytest.mark.slow
def test_a_rover_that_dies_mid_auction_does_not_stall_the_fleet(tmp_path):
    """Rover 3 (the cheapest bidder for unit 11) is killed as soon as the auction for unit 11
    is called: whether it died before bidding or holding an unconfirmed award, another rover
    repairs unit 11 (at once, or after the award's hold-off), and the others report the
    network valid but for vehicle 3."""
    fleet = Fleet(tmp_path)
    ground = Ground(fleet)
    watch, until = ground.watch, ground.until

    async def run() -> None:
        async with ground.running():
            await ground.until_valid()
            starts = {v: watch.track[v][-1] for v in ROVERS}
            ground.units[11] = HIDDEN
            await until(lambda: any(c.unit == 11 for c in watch.calls), 20, "no auction for unit 11")
            ground.killed.add("rover3")
            fleet.procs["rover3"].kill()
            t1 = time.monotonic()
            await until(lambda: watch.all_say(False, {3}, t1, rovers=(1, 2)), 90,
                        "unit 11 was not repaired without rover 3")
            moved = {v for v in ROVERS if math.dist(starts[v], watch.track[v][-1]) > 1.0}
            assert len(moved) == 1 and moved <= {1, 2}, (moved, watch.awards)
            winner = next(iter(moved))
            assert visible(FIELD, np.array([watch.track[winner][-1]]), np.array([HIDDEN]))[0, 0]

    fleet.run(run())


@pytest.mark.slow
def test_two_units_that_stray_at_once_do_not_send_one_rover_two_ways(tmp_path):
    """Units 11 and 12 walk behind the obstacle at the same moment (two events in one round):
    every rover drives at most one repair at a time (no repair order replaces another), and
    both are repaired."""
    fleet = Fleet(tmp_path, units={**UNITS, 12: (30.0, 85.0)})
    ground = Ground(fleet)
    watch, until = ground.watch, ground.until

    async def run() -> None:
        async with ground.running():
            await ground.until_valid()
            ground.units[11], ground.units[12] = HIDDEN, (50.0, 66.0)
            t1 = time.monotonic()
            # a short repair may end before every rover has reported both: one report will do
            await until(lambda: any(t > t1 and watch.roster.ids(r.missing) == {11, 12} for t, _, r in watch.history),
                        10, "the two units were not missed together")
            t2 = time.monotonic()
            await until(lambda: watch.all_say(True, set(), t2), 120, "validity never came back")
            # validity returns as the winner enters the goal region, a little before its order
            # ends and its move (with the outcome) is published
            await until(lambda: any(d.get("kind") == "move" for d in watch.decisions)
                        and all(s.order_id == 0 for s in watch.states.values()), 60, "a move never ended")

    fleet.run(run())
    moves = [d for d in watch.decisions if d.get("kind") == "move"]
    assert moves and not any(d["outcome"] == "aborted" for d in moves), moves
    for v in ROVERS:  # one rover's moves one after the other
        spans = sorted((d["t"], d["t"] + d.get("drive_s", 0.0)) for d in moves if d["winner"] == v)
        assert all(a[1] <= b[0] + 0.5 for a, b in zip(spans, spans[1:])), (v, moves)
    assert {d["unit"] for d in moves} <= {11, 12}


@pytest.mark.slow
def test_with_a_camera_the_units_seen_are_the_units_it_detects(tmp_path):
    """A rover whose camera (a video file rendered by `sim.camera`: unit 11's marker 8 m ahead)
    sees unit 11, of which no beacon is heard, and not unit 10, whose beacon says it is in
    line of sight: with a camera, units are what the camera detects."""
    import cv2

    from sim.camera import Pose, Renderer, UnitLook

    renderer = Renderer(FIELD, [UnitLook(11, 18.0, 10.0)])
    video = tmp_path / "camera.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480))
    for k in range(20):
        writer.write(renderer.render(Pose(10.0, 10.0, 0.02 * (k % 5))).image)
    writer.release()
    assert video.stat().st_size > 0
    master = os.urandom(32)
    key_file = tmp_path / "master.key"
    key_file.write_text(master.hex())
    key_file.chmod(0o600)
    port = free_port()
    lat, lon = FIELD.to_geo([(10.0, 10.0)])[0]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = []
    with open(tmp_path / "sim.log", "w") as log:
        sim = subprocess.Popen([sys.executable, "-m", "sim.cli", "vehicle", "--home", f"{lat:.9f},{lon:.9f},0",
                                "--listen", "tcp:127.0.0.1:0", "--sysid", "1"], cwd=REPO, env=env,
                               stdout=subprocess.PIPE, stderr=log, text=True)
    procs.append(sim)
    address = sim.stdout.readline().split()[-1]
    cfg = tmp_path / "rover.toml"
    cfg.write_text(config_text(1, FLEET, WORLD, address, key_file=str(key_file), connect=[f"tcp/127.0.0.1:{port}"],
                               tables={"roster": {"vehicles": [1], "units": [10, 11]},
                                       "sensing": {"camera": str(video), "camera_fps": 10.0, "period_s": 0.25, "camera_range_m": 30.0},
                                       "recovery": {"enabled": False}}))
    with open(tmp_path / "rover.log", "w") as log:
        procs.append(subprocess.Popen([sys.executable, "-m", "rover.daemon", "--config", str(cfg)], cwd=REPO,
                                      env=env, stdout=subprocess.DEVNULL, stderr=log))
    watch = Watch(master)

    async def run() -> VehicleState:
        transport = ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)))
        async with transport:
            transport.subscribe(watch.keys.state(), watch.on_state)
            signer = Signer(watch.key, 10)
            deadline = time.monotonic() + 40
            while time.monotonic() < deadline:
                await transport.publish(watch.keys.beacon(10), signer.seal(UnitBeacon(10, 10.0, 30.0, fix=1)))
                s = watch.states.get(1)
                if s is not None and s.seen_units:
                    return s
                await asyncio.sleep(0.2)
            raise AssertionError(f"no unit seen: {watch.states} {(tmp_path / 'rover.log').read_text()[-2000:]}")

    try:
        state = asyncio.run(run())
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
            p.wait(timeout=15)
    from comms.messages import Link
    assert state.seen_units == (11,) and Link.CAMERA in state.links
    assert "Traceback" not in (tmp_path / "rover.log").read_text()
