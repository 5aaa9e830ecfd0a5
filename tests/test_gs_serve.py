"""`sightlink-gs serve` as a real process over Zenoh on loopback, its configuration and its unit.

The service, a process of three vehicles (`tests.gs_fleet_peer`) and this test's own Zenoh
session (standing in for the units and for the rovers' validity reports and auction awards)
form one network. The test asks the service for its picture through `sightlink-gs fleet
status --via-service`, makes the auction hand an event to the ground station, lets units stay
missing past the hold-off, takes its own session away and back, and stops the service.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from comms.auth import Signer, generate_key
from comms.messages import AuctionAward, AuctionCall, AwardKind, UnitBeacon, ValidityReport
from comms.protocol import Roster
from comms.station import StationError, ask_status, open_json
from comms.transport import FleetKeys
from comms.zenoh_transport import ZenohSettings, ZenohTransport
from comms.auth import fleet_key as member_key
from groundstation.serve import parse_config
from planning.errors import SightlinkError
from planning.visibility import visible
from planning.loaders import world_from_geojson
from planning.world import World

import unitfiles
from helpers import ROOT, free_port, free_ports, start_module, stop_processes

EXAMPLE = ROOT / "systemd" / "gs.example.toml"
UNIT = ROOT / "systemd" / "sightlink-gs.service"
FLEET = "gstest"
STATION = 0xFF00
VEHICLES = {1: (10.0, 10.0), 2: (15.0, 12.0), 3: (90.0, 90.0)}
UNITS = {101: (20.0, 85.0), 102: (85.0, 20.0)}
ROSTER = Roster(tuple(VEHICLES), tuple(UNITS))


def world_json() -> dict:
    """A 100 m square with a wall in the middle: units on either side need their own vehicle."""
    square = [[0, 0], [100, 0], [100, 100], [0, 100], [0, 0]]
    wall = [[30, 30], [70, 30], [70, 70], [30, 70], [30, 30]]
    return {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"role": "boundary"}, "geometry": {"type": "Polygon", "coordinates": [square]}},
        {"type": "Feature", "properties": {"role": "obstacle"}, "geometry": {"type": "Polygon", "coordinates": [wall]}}]}


def write_setup(tmp: Path, ports: list[int], **limits) -> tuple[Path, Path, bytes]:
    key = generate_key()
    key_file = tmp / "fleet.key"
    fd = os.open(key_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    (tmp / "world.geojson").write_text(json.dumps(world_json()))
    lim = {"hold_off_s": 1.5, "min_interval_s": 1.0, "clearance_m": 0.5, **limits}
    cfg = tmp / "gs.toml"
    cfg.write_text(f'fleet = "{FLEET}"\nstation_id = {STATION}\nworld = "world.geojson"\n'
                   f'[security]\nkey_file = "fleet.key"\n'
                   f'[roster]\nvehicles = {list(VEHICLES)}\nunits = {list(UNITS)}\n'
                   f'[zenoh]\nlisten = ["tcp/127.0.0.1:{ports[1]}"]\nconnect = ["tcp/127.0.0.1:{ports[0]}"]\n'
                   "[limits]\n" + "".join(f"{k} = {v}\n" for k, v in lim.items()))
    return cfg, key_file, key


def gs(*argv: str, **kw) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "groundstation.cli", *argv], capture_output=True, text=True,
                          timeout=kw.pop("timeout", 60), cwd=ROOT, env=env, **kw)


class Driver:
    """This test's Zenoh session: unit beacons, validity reports and awards, decisions heard."""

    def __init__(self, key: bytes, port: int) -> None:
        self.key = key
        self.member = member_key(key)
        self.port = port
        self.keys = FleetKeys(FLEET)
        self.signers = {m: Signer(self.member, m) for m in ROSTER.members}
        self.decisions: list[dict] = []
        self.transport: ZenohTransport | None = None
        self._beacons: asyncio.Task | None = None

    async def open(self) -> None:
        self.transport = ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{self.port}",)))
        await self.transport.open()
        self.transport.subscribe(self.keys.gs_decisions(), self._on_decision)
        self._beacons = asyncio.ensure_future(self._beacon_loop())

    async def close(self) -> None:
        self._beacons.cancel()
        await asyncio.gather(self._beacons, return_exceptions=True)
        await self.transport.close()

    def _on_decision(self, key: str, payload: bytes) -> None:
        self.decisions.append(open_json(self.member, payload)[0])

    async def _beacon_loop(self) -> None:
        while True:
            for u, (x, y) in UNITS.items():
                await self.transport.publish(self.keys.beacon(u), self.signers[u].seal(UnitBeacon(u, x, y)))
            await asyncio.sleep(0.3)

    async def publish(self, key: str, sender: int, message) -> None:
        await self.transport.publish(key, self.signers[sender].seal(message))

    async def decision(self, count: int, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while len(self.decisions) < count:
            assert time.monotonic() < deadline, f"only {len(self.decisions)} decision(s) heard"
            await asyncio.sleep(0.05)
        return self.decisions[count - 1]


def check_orders(decision: dict, world: World, orders_file: Path) -> None:
    """Every order accepted, signed by the station, ending at a point that sees its units."""
    assert decision["outcome"] == "ordered", decision
    sent = [json.loads(line) for line in orders_file.read_text().splitlines()]
    by_id = {o["order_id"]: o for o in sent}
    units = np.asarray(list(UNITS.values()))
    seen = np.zeros(len(units), bool)
    for order in decision["orders"]:
        assert order["status"] == "accepted"
        got = by_id[order["order_id"]]
        assert got["vehicle"] == order["vehicle"] and got["sender"] == STATION
        assert np.allclose(got["waypoints"], order["waypoints"], atol=1e-3)  # float32 on the wire
        end = np.asarray(order["waypoints"][-1])[None]
        seen |= np.asarray(visible(world, end, units), bool)[0]
    for name, vehicle in decision["inputs"]["vehicles"].items():
        if int(name) in decision["placement"]["idle"]:
            seen |= np.asarray(visible(world, np.asarray(vehicle)[None], units), bool)[0]
    assert seen.all(), "the placement leaves a unit unseen"


@pytest.mark.slow
def test_service_keeps_the_picture_places_on_demand_and_stops_cleanly(tmp_path):
    ports = free_ports(3)
    cfg, key_file, key = write_setup(tmp_path, ports)
    world = world_from_geojson(world_json())
    orders_file = tmp_path / "orders.jsonl"
    orders_file.write_text("")
    spec = ",".join(f"{v}:{x},{y}" for v, (x, y) in VEHICLES.items())
    fleet = start_module("tests.gs_fleet_peer", "--key", key.hex(), "--fleet", FLEET,
                         "--vehicles", spec, "--listen", f"tcp/127.0.0.1:{ports[2]}",
                         "--connect", f"tcp/127.0.0.1:{ports[0]},tcp/127.0.0.1:{ports[1]}",
                         "--orders", str(orders_file))
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    notify.settimeout(20)
    service = start_module("groundstation.cli", "-v", "serve", "--config", str(cfg), stdout=subprocess.PIPE,
                           env={"NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "1000000"})
    status_cmd = ["fleet", "status", "--via-service", "--json", "--fleet", FLEET, "--key-file", str(key_file),
                  "--connect", f"tcp/127.0.0.1:{ports[1]}"]

    def status(required: bool = True) -> dict:
        out = gs(*status_cmd)
        assert out.returncode == 0 or not required, out.stderr
        return json.loads(out.stdout) if out.returncode == 0 else {}

    async def scenario() -> None:
        driver = Driver(key, ports[0])
        await driver.open()
        try:
            # 1. the picture: every vehicle's state and every unit's beacon, fresh
            deadline = time.monotonic() + 30
            while True:
                picture = await asyncio.to_thread(status, False)
                if len(picture.get("vehicles", [])) == 3 and len(picture.get("units", [])) == 2:
                    break
                assert time.monotonic() < deadline, picture
                await asyncio.sleep(0.5)
            assert {v["vehicle_id"] for v in picture["vehicles"]} == set(VEHICLES)
            assert all(v["age_s"] < 5 for v in picture["vehicles"] + picture["units"])
            assert picture["decisions"] == 0 and picture["connected"]
            text = await asyncio.to_thread(gs, *[a for a in status_cmd if a != "--json"])
            assert text.returncode == 0 and "3 vehicle(s), 2 unit(s)" in text.stdout

            # 2. the auction hands unit 102 to the ground station: a placement, signed orders
            award = AuctionAward(1, 77, 102, AwardKind.GROUND_STATION)
            await driver.publish(driver.keys.auction_news(1), 1, AuctionCall(1, 77, 102, ROSTER.digest, 1500))
            await driver.publish(driver.keys.auction_news(1), 1, award)
            first = await driver.decision(1, 30)
            assert first["event"] == {"kind": "auction", "auctioneer": 1, "event": 77, "unit": 102}
            assert set(map(int, first["inputs"]["vehicles"])) == set(VEHICLES)
            assert first["placement"]["case"] in ("static", "single", "patrol")
            check_orders(first, world, orders_file)
            # a repeated award of the same event is no new decision
            await driver.publish(driver.keys.auction_news(1), 1, award)

            # 3. unit 101 missing from the reports, no repair awarded: the hold-off expires
            report = ValidityReport(2, 5, ROSTER.digest, False, ROSTER.bitmap([101]), 4, 100, 30)
            for _ in range(10):
                await driver.publish(driver.keys.validity_report(2), 2, report)
                await asyncio.sleep(0.3)
            second = await driver.decision(2, 30)
            assert second["event"]["kind"] == "hold_off" and second["event"]["units"] == [101]
            assert second["outcome"] in ("ordered", "in_place")
            assert len(driver.decisions) == 2
            picture = await asyncio.to_thread(status)
            assert picture["decisions"] == 2 and picture["validity"]["missing_units"] == [101]

            # 4. a valid report clears the unit: no third decision
            ok = ValidityReport(2, 6, ROSTER.digest, True, ROSTER.bitmap([]), 4, 100, 30)
            await driver.publish(driver.keys.validity_report(2), 2, ok)
            await asyncio.sleep(2.5)
            assert len(driver.decisions) == 2
        finally:
            await driver.close()

        # 5. the test's session goes away (the units with it) and comes back
        await asyncio.sleep(3)
        gone = await asyncio.to_thread(status)
        assert all(u["age_s"] > 2 for u in gone["units"])
        driver = Driver(key, ports[0])
        await driver.open()
        try:
            deadline = time.monotonic() + 30
            while True:
                back = await asyncio.to_thread(status)
                if all(u["age_s"] < 1.5 for u in back["units"]):
                    break
                assert time.monotonic() < deadline, back
                await asyncio.sleep(0.5)
        finally:
            await driver.close()

    try:
        # systemd's side: READY=1 once serving, then WATCHDOG=1 every WATCHDOG_USEC / 2
        said = []
        while not ("READY=1" in said and said.count("WATCHDOG=1") >= 2):
            said += notify.recv(4096).decode().splitlines()
        asyncio.run(scenario())
        service.send_signal(signal.SIGTERM)
        out, err = service.communicate(timeout=20)
        assert service.returncode == 0, err
        assert "Traceback" not in err
        assert "decision 1 on auction: ordered" in err
    finally:
        notify.close()
        stop_processes([service, fleet])


def test_the_radio_carries_the_new_keys():
    from comms.xbee_transport import KEY_KINDS, key_of, parse_key
    keys = FleetKeys(FLEET)
    for key in (keys.gs_status(STATION), keys.auction_news(3)):
        kind, ident = parse_key(keys, key)
        assert key_of(keys, kind, ident) == key
    assert len(set(KEY_KINDS.values())) == len(KEY_KINDS)


def test_status_answer_must_authenticate(tmp_path):
    port = free_port()
    key, other = generate_key(), generate_key()

    async def run() -> None:
        async with ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",))) as server, \
                ZenohTransport(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",))) as client:
            from comms.station import seal_json
            from comms.transport import Reply

            async def forged(key_expr: str, nonce: bytes) -> Reply:
                return Reply(seal_json(Signer(member_key(other), STATION), {"fleet": "x"}, nonce))

            server.serve(FleetKeys(FLEET).gs_status(STATION), forged)
            await asyncio.sleep(0.5)
            with pytest.raises(StationError, match="does not verify"):
                await ask_status(client, FleetKeys(FLEET), STATION, member_key(key), 3.0)

    asyncio.run(run())


# ------------------------------------------------------------------ configuration


def example_config(tmp_path: Path) -> Path:
    from comms.auth import Role, issue
    issue("demo", {1: Role.ROVER, 2: Role.ROVER, 3: Role.ROVER, 101: Role.UNIT, STATION: Role.GROUND_STATION},
          tmp_path / "issued")
    (tmp_path / "issued" / "gs-65280.key").rename(tmp_path / "gs.key")
    for name in ("roster.json", "authority.pub"):
        (tmp_path / "issued" / name).rename(tmp_path / name)
    cfg = tmp_path / "gs.toml"
    cfg.write_text(EXAMPLE.read_text().replace("$CREDENTIALS_DIRECTORY/", str(tmp_path) + "/")
                   .replace('"/etc/sightlink/world.geojson"', '"urban"'))
    return cfg


def test_example_configuration_is_valid(tmp_path):
    cfg = example_config(tmp_path)
    out = gs("serve", "--config", str(cfg), "--check")
    assert out.returncode == 0, out.stderr
    assert "fleet demo, station 65280" in out.stdout


@pytest.mark.parametrize("change, message", [
    (lambda t: t.replace('fleet = "demo"', 'fleet = "no spaces"'), "fleet"),
    (lambda t: t.replace("station_id = 65280", "station_id = 7"), "station_id"),
    (lambda t: t.replace("vehicles = [1, 2, 3]", "vehicles = [1, 1]"), "roster.vehicles"),
    (lambda t: t.replace("vehicles = [1, 2, 3]", "vehicles = []"), "roster.vehicles"),
    (lambda t: t.replace("hold_off_s = 10.0", "hold_off_s = -1.0"), "limits.hold_off_s"),
    (lambda t: t.replace("max_waypoints = 64", "max_waypoints = 1000"), "limits.max_waypoints"),
    (lambda t: t + "\n[limits2]\nx = 1\n", "limits2"),
    (lambda t: t.replace("hold_off_s = 10.0", "hold_of_s = 10.0"), "limits.hold_of_s"),
    (lambda t: t.replace('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["nowhere"]'), "zenoh"),
    (lambda t: t.replace("[zenoh]", "[zenoh_off]"), "zenoh_off"),
    (lambda t: t.replace('world = "urban"', 'world = "no-such-world.geojson"'), "no-such-world"),
    (lambda t: t.replace("window_s = 30", "window_s = 0"), "security.window_s"),
    (lambda t: t + "\n[xbee]\nbaud = 9600\n", "xbee"),
    (lambda t: "fleet = ", "TOML"),
])
def test_bad_configuration_is_one_line_and_exit_2(tmp_path, change, message):
    cfg = example_config(tmp_path)
    cfg.write_text(change(cfg.read_text()))
    out = gs("serve", "--config", str(cfg), "--check")
    assert out.returncode == 2, out
    assert out.stderr.count("\n") == 1 and message in out.stderr and "Traceback" not in out.stderr


def test_key_file_readable_by_others_is_refused(tmp_path):
    cfg = example_config(tmp_path)
    (tmp_path / "gs.key").chmod(0o640)
    out = gs("serve", "--config", str(cfg), "--check")
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "chmod 600" in out.stderr
    out = gs("serve", "--config", str(tmp_path / "missing.toml"))
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "no such file" in out.stderr


def test_parse_config_needs_a_transport_and_a_key(tmp_path):
    key_file = tmp_path / "k"
    key_file.write_text(generate_key().hex())
    key_file.chmod(0o600)
    base = {"fleet": "f", "world": "urban", "security": {"key_file": str(key_file)}, "roster": {"vehicles": [1]}}
    with pytest.raises(SightlinkError, match="no transport"):
        parse_config(base)
    with pytest.raises(SightlinkError, match="identity_file"):
        parse_config({**base, "security": {}, "zenoh": {"listen": ["tcp/127.0.0.1:1"]}})
    conf = parse_config({**base, "zenoh": {"listen": ["tcp/127.0.0.1:1"]}, "limits": {"range_m": 50}})
    assert conf.limits.range_m == 50.0 and conf.station_id == STATION


# ------------------------------------------------------------------ systemd unit


@pytest.mark.skipif(not unitfiles.HAVE_ANALYZE, reason="systemd-analyze not installed")
def test_systemd_unit_verifies_cleanly(tmp_path):
    assert unitfiles.verify_errors(unitfiles.for_this_machine(UNIT, tmp_path, "sightlink-gs")) == ""
    text = UNIT.read_text()
    for directive in ["Type=notify", "WatchdogSec=", "Restart=on-failure", "DynamicUser=yes",
                      "ProtectSystem=strict", "NoNewPrivileges=yes", "SystemCallErrorNumber=EPERM",
                      "LoadCredential=gs.key:", "serve --config /etc/sightlink/gs.toml"]:
        assert directive in text


@pytest.mark.skipif(not unitfiles.HAVE_ANALYZE, reason="systemd-analyze not installed")
def test_systemd_unit_exposure_is_low(tmp_path):
    assert unitfiles.exposure(unitfiles.for_this_machine(UNIT, tmp_path, "sightlink-gs")) <= 2.0


# ------------------------------------------------------------------ when the service steps in


def test_hold_off_waits_for_an_awarded_repair_and_the_auction_asks_at_once(tmp_path):
    from comms.messages import VehicleState
    from groundstation.serve import GroundStation

    cfg, _, key = write_setup(tmp_path, [1, 2], hold_off_s=10.0, min_interval_s=30.0)
    from groundstation.serve import load_config
    config = load_config(cfg)
    now = [0.0]
    station = GroundStation(config, world_from_geojson(world_json()),
                            ZenohTransport(config.zenoh), clock=lambda: now[0])
    member = member_key(key)
    keys = FleetKeys(FLEET)
    signer = {m: Signer(member, m) for m in ROSTER.members + (9,)}

    def report(sender: int, missing: list[int]) -> None:
        msg = ValidityReport(sender, int(now[0]), ROSTER.digest, not missing, ROSTER.bitmap(missing), 1, 1, 1)
        station._on_report(keys.validity_report(sender), signer[sender].seal(msg))

    def award(kind: AwardKind, unit: int, event: int, cost: float = 0.0, sender: int = 1) -> None:
        msg = AuctionAward(sender, event, unit, kind, 2 if kind == AwardKind.AWARDED else 0xFFFF, cost, 100)
        # an award counts only for an event its auctioneer called
        station._on_auction(keys.auction_news(sender), signer[sender].seal(AuctionCall(sender, event, unit, 0, 1500)))
        station._on_auction(keys.auction_news(sender), signer[sender].seal(msg))

    report(2, [101])
    assert station.due() == (None, 10.0)
    now[0] = 1.0
    award(AwardKind.AWARDED, 101, 5, cost=20.0)          # a rover drives 20 m: until 1 + 20 + 10
    now[0] = 5.0
    report(2, [101])                                       # under repair: does not count
    assert station.due()[0] is None
    now[0] = 32.0
    report(3, [101])
    assert station.due() == (None, 42.0)
    now[0] = 42.5
    event, _ = station.due()
    assert event["kind"] == "hold_off" and event["units"] == [101]
    # a valid report clears the unit
    report(3, [])
    assert station.due() == (None, None)
    # the auction's "ground_station" is acted on at once, once per event
    award(AwardKind.GROUND_STATION, 102, 6)
    award(AwardKind.GROUND_STATION, 102, 6)
    assert station.due()[0] == {"kind": "auction", "auctioneer": 1, "event": 6, "unit": 102}
    assert station.due()[0] is None
    # frames of strangers, forgeries and a vehicle speaking for another are counted and dropped
    station._on_auction(keys.auction_news(9), signer[9].seal(AuctionAward(9, 1, 101, AwardKind.GROUND_STATION)))
    station._on_state(keys.state(1), Signer(generate_key(), 1).seal(VehicleState(1, 1.0, 1.0, 0.0)))
    station._on_state(keys.state(2), signer[2].seal(VehicleState(1, 1.0, 1.0, 0.0)))
    assert station.due()[0] is None and not station.states
    assert sum(station.drops.values()) == 3, station.drops


@pytest.mark.slow
@pytest.mark.skipif(not unitfiles.HAVE_ANALYZE, reason="systemd-analyze not installed")
def test_service_runs_under_its_units_system_call_filter(tmp_path):
    pytest.importorskip("pyseccomp")
    ports = free_ports(2)
    cfg, key_file, _ = write_setup(tmp_path, ports)
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    notify.settimeout(30)
    env = dict(os.environ, PYTHONPATH=str(ROOT), NOTIFY_SOCKET=str(tmp_path / "notify"), OPENBLAS_NUM_THREADS="1")
    proc = unitfiles.popen_under_filter(UNIT, [sys.executable, "-m", "groundstation.cli", "serve", "--config", str(cfg)],
                                        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        said = []
        while "READY=1" not in said:
            said += notify.recv(4096).decode().splitlines()
        out = gs("fleet", "status", "--via-service", "--json", "--fleet", FLEET, "--key-file", str(key_file),
                 "--connect", f"tcp/127.0.0.1:{ports[1]}")
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout)["station_id"] == STATION
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
    finally:
        notify.close()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_a_decision_without_fresh_vehicles_or_transport_is_recorded_not_fatal(tmp_path):
    from comms.messages import VehicleState
    from groundstation.serve import GroundStation, load_config

    cfg, _, key = write_setup(tmp_path, [1, 2], state_max_age_s=2.0)
    config = load_config(cfg)
    now = [0.0]
    station = GroundStation(config, world_from_geojson(world_json()), ZenohTransport(config.zenoh),
                            clock=lambda: now[0])
    keys, member = FleetKeys(FLEET), member_key(key)
    for v, (x, y) in VEHICLES.items():
        station._on_state(keys.state(v), Signer(member, v).seal(VehicleState(v, x, y, 0.0)))
    station._on_beacon(keys.beacon(101), Signer(member, 101).seal(UnitBeacon(101, 50.0, 50.0)))  # in the wall
    now[0] = 5.0  # every state is now too old
    decision = asyncio.run(station.decide({"kind": "hold_off", "units": [101]}))
    assert decision["outcome"] == "no_vehicles"
    assert decision["inputs"]["left_out"] == {"1": "state 5.0 s old", "2": "state 5.0 s old",
                                              "3": "state 5.0 s old", "101": "beacon 5.0 s old",
                                              "102": "no beacon heard"}
    # the transport is not open: the decision is kept and counted as not published
    assert station.drops["decision not published"] == 1 and station.decisions == [decision]
    assert station.status()["decisions"] == 1


def test_central_policy_places_whenever_the_network_is_invalid_and_off_never(tmp_path):
    from groundstation.serve import GroundStation, load_config

    keys = FleetKeys(FLEET)
    for policy in ("central", "off"):
        (tmp_path / policy).mkdir()
        cfg, _, key = write_setup(tmp_path / policy, [1, 2], hold_off_s=10.0, min_interval_s=5.0, policy=f'"{policy}"')
        config = load_config(cfg)
        assert config.limits.policy == policy
        now = [0.0]
        station = GroundStation(config, world_from_geojson(world_json()), ZenohTransport(config.zenoh),
                                clock=lambda: now[0])
        signer = {m: Signer(member_key(key), m) for m in ROSTER.members}

        def report(sender: int, missing: list[int]) -> None:
            msg = ValidityReport(sender, int(now[0]), ROSTER.digest, not missing, ROSTER.bitmap(missing), 1, 1, 1)
            station._on_report(keys.validity_report(sender), signer[sender].seal(msg))

        report(1, [])
        assert station.due() == (None, None)
        now[0] = 0.5
        report(2, [101])
        event, _ = station.due()
        if policy == "off":  # watch only: neither the report nor the auction's hand-over moves anybody
            station._on_auction(keys.auction_news(1), signer[1].seal(AuctionAward(1, 6, 102, AwardKind.GROUND_STATION)))
            assert event is None and station.due() == (None, None)
            continue
        # at once, with no hold-off: the whole fleet is re-placed
        assert event == {"kind": "invalid", "initiator": 2, "round_id": 0, "units": [101]}
        station._last_placement, station._busy_until = 0.0, 8.0  # as decide() leaves them for a 8 s drive
        assert station.due() == (None, 8.0)
        now[0] = 8.5
        assert station.due()[0]["kind"] == "invalid"
        report(3, [])  # the newest report says valid: nothing to do
        assert station.due() == (None, None)

    (tmp_path / "bad").mkdir()
    cfg, _, _ = write_setup(tmp_path / "bad", [1, 2], policy='"anarchy"')
    with pytest.raises(SightlinkError, match="limits.policy"):
        load_config(cfg)
