"""The attacks of issue 20, against live processes, over Zenoh on loopback and over XBee.

The fleet's identities come from `sightlink-gs fleet keys`. The attacker holds exactly what one
captured member keeps on disk (its identity file, the roster, the authority's public key) and
talks through its own transport: a Zenoh session, or its own XBee module on the radio
emulator (`sim.radio`). The victim is a real `sightlink-gs serve` process whose only transport
is that network; what it did is read from the picture it logs when it stops (an XBee-only
service answers no status request: its picture does not fit a radio frame). One victim takes
every attack in turn, since each leaves it honest: forged unit beacons and a future-stamped
flood, a forged ground-station award, absurd values, a runtime revocation (roster reloaded on
SIGHUP), and over Zenoh a spoofed status answer to `sightlink-gs fleet status --via-service`.
Then a rover daemon that drives (the simulator's autopilot) is attacked, over each network, and
its true position read from the simulator; and a unit daemon takes a revocation on SIGHUP. Each would fail on the one-fleet-key design: there a captured
rover held the key that signed every beacon, award and status answer.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from comms import codec
from comms.auth import (
    Credentials, MemberRoster, Role, Signer, generate_key, issue, load_identity, load_key, load_public_key, load_roster,
    now_ms, private_key, security_table,
)
from comms.messages import AuctionAward, AuctionCall, AwardKind, UnitBeacon, VehicleState
from comms.station import seal_json
from comms.transport import FleetKeys, Reply
from comms.xbee_transport import XBeeConfig, XBeeTransport
from comms.zenoh_transport import ZenohSettings, ZenohTransport
from sim.radio import RadioConfig, RadioThread

from helpers import ROOT, free_ports, start_module, stop_processes
from test_gs_serve import world_json

FLEET = "attack"
STATION = 0xFF00
VEHICLES = (1, 2, 3)
UNITS = (101, 102)
KEYS = FleetKeys(FLEET)


def cli(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "groundstation.cli", *argv], capture_output=True, text=True,
                          timeout=60, cwd=ROOT)


MEMBERS = {**{v: Role.ROVER for v in VEHICLES}, **{u: Role.UNIT for u in UNITS}, STATION: Role.GROUND_STATION}


def issue_keys(out: Path) -> None:
    """What `sightlink-gs fleet keys --rovers 1,2,3 --units 101,102` writes (`comms.auth.issue`),
    without a process: the ground-station test runs the command for its revocation."""
    issue(FLEET, MEMBERS, out)


def revoked(keys: Path, member: int) -> bytes:
    """The next roster without `member`, signed by the fleet's authority (`fleet keys --from`)."""
    authority = private_key(load_key(keys / "authority.key"))
    old = load_roster(keys / "roster.json", authority.public_key())
    return MemberRoster(FLEET, old.version + 1, [m for i, m in old.members.items() if i != member]).signed(authority)


def foreign_roster(keys: Path) -> bytes:
    """A newer roster of the same members, signed by another authority."""
    old = load_roster(keys / "roster.json", load_public_key(keys / "authority.pub"))
    return MemberRoster(FLEET, 9, old.members.values()).signed(private_key(generate_key()))


def captured(keys: Path, member: int, role: Role) -> Credentials:
    """What the attacker holds: one member's files, nothing else."""
    return Credentials.from_files(member, **security_table(keys, member, role))


def raw_frame(signer_key, sender: int, code: int, body: bytes, ts: int | None = None, seq: int = 1) -> bytes:
    """A frame with any body, signed with `signer_key` (the encoder would refuse absurd values)."""
    head = codec.HEADER.pack(codec.FORMAT_VERSION, code, sender, seq, (ts or now_ms()).to_bytes(6, "little"))
    return head + body + signer_key.sign(head + body)


async def until_logged(path: Path, needle: str, proc: subprocess.Popen, count: int = 1,
                       timeout: float = 30.0) -> str:
    """The log once it holds `needle` `count` times (the process still running); the event loop
    runs meanwhile (the test's own publishers go on)."""
    deadline = time.monotonic() + timeout
    while (text := path.read_text()).count(needle) < count:
        assert proc.poll() is None and time.monotonic() < deadline, f"no {needle!r} x{count} in:\n{text[-3000:]}"
        await asyncio.sleep(0.05)
    return text


def wait_log(path: Path, needle: str, proc: subprocess.Popen, count: int = 1) -> str:
    return asyncio.run(until_logged(path, needle, proc, count))


class Victim:
    """A `sightlink-gs serve` whose only transport is `network`; the attacker's endpoint beside it."""

    def __init__(self, tmp: Path, network: str, radio: RadioThread | None) -> None:
        self.tmp, self.network, self.radio = tmp, network, radio
        self.keys = tmp / "keys"
        issue_keys(self.keys)
        (tmp / "world.geojson").write_text(json.dumps(world_json()))
        sec = security_table(self.keys, STATION, Role.GROUND_STATION)
        self.hub, gs_port = free_ports(2)
        link = (f'[zenoh]\nlisten = ["tcp/127.0.0.1:{gs_port}"]\nconnect = ["tcp/127.0.0.1:{self.hub}"]\n'
                if network == "zenoh" else f'[xbee]\nport = "{radio.ports[0]}"\n')
        self.ports = (self.hub, gs_port)
        cfg = tmp / "gs.toml"
        cfg.write_text(f'fleet = "{FLEET}"\nstation_id = {STATION}\nworld = "world.geojson"\n[security]\n'
                       + "".join(f'{k} = "{v}"\n' for k, v in sec.items())
                       + f"[roster]\nvehicles = {list(VEHICLES)}\nunits = {list(UNITS)}\n" + link
                       + "[limits]\nhold_off_s = 1000\nmin_interval_s = 1.0\n")
        self.log = tmp / "gs.log"
        with open(self.log, "w") as err:
            self.proc = start_module("groundstation.cli", "-v", "serve", "--config", str(cfg), stderr=err)
        wait_log(self.log, "serving fleet", self.proc)

    def transport(self):
        """The attacker's own endpoint: a Zenoh session the service connects to, or a second radio."""
        if self.network == "zenoh":
            return ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{self.hub}",)))
        return XBeeTransport(XBeeConfig(port=self.radio.ports[1]), KEYS)

    async def attack(self, act) -> None:
        async with self.transport() as t:
            if self.network == "zenoh":
                deadline = time.monotonic() + 10
                while not t.connected() and time.monotonic() < deadline:
                    await asyncio.sleep(0.05)
                await asyncio.sleep(1.5)  # the service's subscriptions reach this session
            await act(t)
            await asyncio.sleep(1.0)  # the last frames are through (the radio: fragments reassembled)

    def hup(self, expect: str) -> None:
        """SIGHUP, then wait until the service logged `expect` (one more time than before)."""
        before = self.log.read_text().count(expect)
        self.proc.send_signal(signal.SIGHUP)
        wait_log(self.log, expect, self.proc, before + 1)

    def stop(self) -> dict:
        """Stop the service; the picture it logged last."""
        stop_processes([self.proc])
        text = self.log.read_text()
        assert "Traceback" not in text, text
        line = [ln for ln in text.splitlines() if "final picture: " in ln][-1]
        return json.loads(line.split("final picture: ", 1)[1])


@pytest.fixture(params=["zenoh", "xbee"])
def victim(request, tmp_path):
    with contextlib.ExitStack() as stack:
        radio = stack.enter_context(RadioThread(RadioConfig(modules=2))) if request.param == "xbee" else None
        v = Victim(tmp_path, request.param, radio)
        try:
            yield v
        finally:
            if v.proc.poll() is None:
                stop_processes([v.proc])


async def forged_beacons(t, keys: Path, n: int) -> None:
    """A captured rover speaks for unit 101, the captured unit floods future stamps, then the real unit."""
    rover, unit = captured(keys, 3, Role.ROVER), captured(keys, 101, Role.UNIT)
    own, as_unit, flood = rover.signer(), Signer(rover.key, 101), unit.signer()  # as_unit: its key, the unit's id
    for k in range(n):
        await t.publish(KEYS.beacon(101), own.seal(UnitBeacon(101, 90.0, 10.0, 1)))  # a rover speaking for a unit
        await t.publish(KEYS.beacon(101), as_unit.seal(UnitBeacon(101, 90.0, 10.0, 1),
                                                       timestamp_ms=now_ms() + 29_000 + k))
        await t.publish(KEYS.beacon(101), flood.seal(UnitBeacon(101, 80.0, 80.0, 1),  # dropped before the memory
                                                     timestamp_ms=now_ms() + 29_000 + k))
    await asyncio.sleep(0.5)
    # the genuine unit's beacons (a fresh process: its sequence starts over) are still heard
    genuine = Signer(load_identity(keys / "unit-101.key"), 101)
    for _ in range(5):
        await t.publish(KEYS.beacon(101), genuine.seal(UnitBeacon(101, 20.0, 85.0, 1)))
        await asyncio.sleep(0.2)


async def forged_awards(t, keys: Path) -> None:
    """Ground-station awards: under rover 1's id, as itself for rover 1's auction, for an event never called."""
    rover = captured(keys, 3, Role.ROVER)
    s, as_one = rover.signer(), Signer(rover.key, 1)
    await t.publish(KEYS.auction_news(1), as_one.seal(AuctionCall(1, 7, 101, 0, 1500)))
    await t.publish(KEYS.auction_news(1), as_one.seal(AuctionAward(1, 7, 101, AwardKind.GROUND_STATION)))
    await t.publish(KEYS.auction_news(3), s.seal(AuctionAward(1, 7, 101, AwardKind.GROUND_STATION)))
    await t.publish(KEYS.auction_news(3), s.seal(AuctionAward(3, 9, 101, AwardKind.GROUND_STATION)))


async def absurd_values(t, keys: Path) -> None:
    rover, unit = captured(keys, 3, Role.ROVER), captured(keys, 101, Role.UNIT)
    s = rover.signer()
    await t.publish(KEYS.auction_news(3), s.seal(AuctionCall(3, 5, 101, 0, 1500)))
    bodies = [(12, struct.pack("<HIHBHfH", 3, 5, 101, 0, 2, 3.4e38, 100)),   # AWARDED at 3.4e38 m
              (12, struct.pack("<HIHBHfH", 3, 5, 101, 0, 2, -5.0, 100)),     # a negative cost
              (10, struct.pack("<HIHHH", 3, 6, 102, 0, 0))]                  # no bidding window
    for seq, (code, body) in enumerate(bodies, start=100):
        await t.publish(KEYS.auction_news(3), raw_frame(rover.key, 3, code, body, seq=seq))
    # within the codec's bound but far outside this 100 m world
    await t.publish(KEYS.auction_news(3), s.seal(AuctionAward(3, 5, 101, AwardKind.AWARDED, 2, 9e4, 100)))
    await t.publish(KEYS.beacon(101), raw_frame(unit.key, 101, 2, struct.pack("<HffB", 101, 1e7, 5.0, 1)))
    await t.publish(KEYS.beacon(101), unit.signer().seal(UnitBeacon(101, 5000.0, 5.0, 1)))


def status(keys: Path, ports: tuple[int, int], station: int) -> subprocess.CompletedProcess:
    sec = security_table(keys, STATION, Role.GROUND_STATION)
    return cli("fleet", "status", "--via-service", "--station", str(station), "--json", "--fleet", FLEET,
               "--identity-file", sec["identity_file"], "--roster-file", sec["roster_file"],
               "--authority-file", sec["authority_file"], "--listen", f"tcp/127.0.0.1:{free_ports(1)[0]}",
               "--connect", ",".join(f"tcp/127.0.0.1:{p}" for p in ports))


async def spoofed_status(t, keys: Path, ports: tuple[int, int]) -> None:
    """The captured rover answers for a ground-station service: the status command refuses it."""
    signer = captured(keys, 3, Role.ROVER).signer()
    fake = {"fleet": FLEET, "station_id": STATION + 1, "uptime_s": 1, "vehicles": [], "units": [], "decisions": 0,
            "validity": None}

    async def answer(key: str, nonce: bytes) -> Reply:
        return Reply(seal_json(signer, fake, nonce))

    t.serve(KEYS.gs_status(STATION + 1), answer)
    out = await asyncio.get_running_loop().run_in_executor(None, status, keys, ports, STATION + 1)
    assert out.returncode == 2, out.stdout
    assert "member 3 is no ground_station" in out.stderr or "not by 65281" in out.stderr, out.stderr
    assert out.stderr.count("\n") == 1


async def states(t, keys: Path, rovers) -> None:
    """Each rover's genuine state (the test holds their keys, as the rovers would)."""
    for v in rovers:
        s = Signer(load_identity(keys / f"rover-{v}.key"), v)
        for k in range(3):
            await t.publish(KEYS.state(v), s.seal(VehicleState(v, 10.0 + k, 10.0)))
            await asyncio.sleep(0.1)


@pytest.mark.slow
def test_a_captured_member_cannot_move_mute_or_impersonate_through_the_ground_station(victim):
    keys, zenoh = victim.keys, victim.network == "zenoh"
    # on the radio each frame is two packets at 250 kbit/s: the flood's point is made by its kind, not its size
    n = 300 if zenoh else 20

    def revoke() -> None:
        """Rover 3 left out of roster version 2 by the operator's command; before it another
        authority's roster, after it the older roster put back: both refused."""
        roster = keys / "roster.json"
        v1 = roster.read_bytes()
        roster.write_bytes(foreign_roster(keys))
        victim.hup("roster not reloaded")
        (keys / "roster.v1.json").write_bytes(v1)
        done = cli("fleet", "keys", "--fleet", FLEET, "--from", str(keys / "roster.v1.json"), "--authority-file",
                   str(keys / "authority.key"), "--rovers", "1,2", "--units", "101,102", "--out", str(victim.tmp / "v2"))
        assert done.returncode == 0 and "revoked [3]" in done.stdout, done.stderr
        shutil.copy(victim.tmp / "v2" / "roster.json", roster)
        victim.hup("version 2 adopted")
        roster.write_bytes(v1)  # version 1, which still lists rover 3: never taken back
        victim.hup("roster not reloaded")

    async def attacks(t):
        await forged_beacons(t, keys, n)
        await forged_awards(t, keys)
        await absurd_values(t, keys)
        if zenoh:  # the status command speaks Zenoh only
            await spoofed_status(t, keys, victim.ports)
        # (min_interval_s is 1 s: a decision on the forged frames would come while the roster steps run)
        await asyncio.get_running_loop().run_in_executor(None, revoke)
        await states(t, keys, (1, 3))

    asyncio.run(victim.attack(attacks))

    p = victim.stop()
    drops = p["drops"]
    # forged beacons and the flood: none heard, the genuine unit still is
    assert [(u["unit_id"], u["x"], u["y"]) for u in p["units"]] == [(101, 20.0, 85.0)], p
    assert drops.get("beacon: not permitted", 0) >= n - 5 and drops.get("beacon: bad signature", 0) >= n - 5, drops
    assert drops.get("beacon: future", 0) >= n - 5, drops
    # the forged ground-station awards moved nobody
    assert p["decisions"] == 0, p
    assert drops.get("auction: bad signature", 0) == 2, drops
    assert drops.get("auction: not permitted", 0) == 1 and drops.get("auction: award for an event never called") == 1
    # absurd values
    assert drops.get("auction: bad bytes", 0) == 3, drops
    assert drops.get("auction: out of range", 0) == 1 and drops.get("beacon: bad bytes", 0) == 1, drops
    assert drops.get("beacon: out of range", 0) == 1, drops
    # revocation: the revoked rover's genuine states dropped, the others' accepted
    assert p["vehicles"] == [1], p
    assert drops.get("state: not permitted", 0) >= 2, drops
    assert drops.get("roster: bad signature") == 1 and drops.get("roster: not newer") == 1, drops


# --------------------------------------------------------------------------- a rover that drives
SEEN, HIDDEN = (20.0, 20.0), (74.0, 70.0)  # from the rover's start (10, 10): in sight, behind the obstacle


@pytest.mark.slow
@pytest.mark.parametrize("network", ["zenoh", "xbee"])
def test_forged_beacons_and_awards_do_not_make_a_live_rover_drive(tmp_path, network):
    """Rover 1 drives a simulated vehicle and repairs on its own (alone, it wins every auction
    it calls). A captured rover 3 places unit 101 out of sight with forged beacons and awards
    rover 1 forged auctions: the vehicle's true position, read from the simulator by a second
    client, does not move. Then the genuine unit walks out of sight, and the same rover drives:
    the victim could move, and was not moved by the attacker. Over XBee the rover's radio is its
    only transport and the attacker has its own module; forged beacons also come as frames
    rover 3 "passes on" (the relay key, which rovers use on the radio)."""
    sys.path.insert(0, str(ROOT / "tests" / "sitl"))
    from backends import start_vehicle
    from planning.loaders import load_world
    from rover.autopilot import Autopilot
    from rover.config import config_text

    field = load_world("field")
    keys = tmp_path / "keys"
    issue_keys(keys)
    lat, lon = field.to_geo([(10.0, 10.0)])[0]
    hub, port = free_ports(2)
    with contextlib.ExitStack() as stack:
        radio = stack.enter_context(RadioThread(RadioConfig(modules=2))) if network == "xbee" else None
        vehicle = stack.enter_context(start_vehicle("sim", home=(float(lat), float(lon)), speedup=4.0,
                                                    wp_radius=0.5))
        cfg = tmp_path / "rover.toml"
        cfg.write_text(config_text(
            1, FLEET, "field", vehicle.address, security=security_table(keys, 1, Role.ROVER),
            listen=[f"tcp/127.0.0.1:{port}"], connect=[f"tcp/127.0.0.1:{hub}"], state_rate_hz=4.0,
            arrival_tolerance_m=1.0, zenoh=radio is None,
            tables={**({"xbee": {"port": radio.ports[0]}} if radio else {}),
                    "roster": {"vehicles": list(VEHICLES), "units": [101]}, "sensing": {"period_s": 0.25},
                    "validity": {"period_s": 1.0, "min_gap_s": 0.2},
                    # a plan long enough to find the way round the obstacle on a busy machine
                    "recovery": {"enabled": True, "plan_time_s": 1.2, "turning_radius_m": 2.0}}))
        observer = Autopilot(vehicle.observer_address, origin=field.origin, link_timeout=2.0, source_system=245)
        observer.open()
        log = tmp_path / "rover.log"
        with open(log, "w") as err:
            rover = start_module("rover.daemon", "-v", "--config", str(cfg), stderr=err)
        try:
            start = observer.wait_position(30)
            endpoint = (XBeeTransport(XBeeConfig(port=radio.ports[1]), KEYS) if radio else
                        ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{hub}",))))
            moved = asyncio.run(_attack_a_driving_rover(keys, endpoint, log, rover, observer, (start.x, start.y)))
        finally:
            stop_processes([rover])
            observer.close()
    text = log.read_text()
    assert "Traceback" not in text, text[-3000:]
    assert moved > 1.0, f"the genuine unit out of sight never moved the rover:\n{text[-3000:]}"
    drops = json.loads(text.split("frames dropped in all: ", 1)[1].splitlines()[0])
    # 20 under the unit's id first hand and 20 "passed on", 20 signed as rover 3 itself
    assert drops.get("beacon: bad signature", 0) >= 35 and drops.get("beacon: not permitted", 0) >= 15, drops
    assert drops.get("auction: bad signature", 0) >= 3, drops
    assert drops.get("state: not permitted", 0) >= 6, drops  # the revoked rover's genuine states


async def _attack_a_driving_rover(keys: Path, endpoint, log: Path, rover, observer, start) -> float:
    unit = Signer(load_identity(keys / "unit-101.key"), 101)
    attacker = captured(keys, 3, Role.ROVER)
    own, as_unit, as_one = attacker.signer(), Signer(attacker.key, 101), Signer(attacker.key, 1)
    where = {"unit": SEEN}
    heard = asyncio.Event()

    def away() -> float:
        s = observer.wait_position(10)
        return math.dist(start, (s.x, s.y))

    async with endpoint as t:
        t.subscribe(KEYS.state(1), lambda k, d: heard.set())

        async def beacons() -> None:  # the genuine unit, where it really is
            while True:
                await t.publish(KEYS.beacon(101), unit.seal(UnitBeacon(101, *where["unit"], 1)))
                await asyncio.sleep(0.25)

        await asyncio.wait_for(heard.wait(), 30)
        await asyncio.sleep(1.0)  # the rover's subscriptions reach this session before the first beacon
        task = asyncio.create_task(beacons())
        try:
            await until_logged(log, "units []", rover)  # its validity rounds see the unit: nothing to repair
            # unit 101 placed behind the obstacle: under the unit's id with the rover's key, and as itself
            for k in range(20):
                await t.publish(KEYS.beacon(101), as_unit.seal(UnitBeacon(101, *HIDDEN, 1)))
                await t.publish(KEYS.beacon(101), own.seal(UnitBeacon(101, *HIDDEN, 1)))
                await t.publish(KEYS.relay(3), as_unit.seal(UnitBeacon(101, *HIDDEN, 1)))  # "passed on"
                if k % 5 == 0:  # awards for rover 1: under its own id (an auction it "ran"), and as rover 3
                    e = 100 + k
                    await t.publish(KEYS.auction_news(1), as_one.seal(AuctionCall(1, e, 101, 0, 300)))
                    await t.publish(KEYS.auction_news(1), as_one.seal(
                        AuctionAward(1, e, 101, AwardKind.AWARDED, 1, 20.0, 100)))
                    await t.publish(KEYS.auction_news(3), own.seal(
                        AuctionAward(3, e, 101, AwardKind.AWARDED, 1, 20.0, 100)))  # never called
                await asyncio.sleep(0.1)
            await asyncio.sleep(3.0)  # a repair would have started: validity every second, bids within the 1.5 s window
            assert rover.poll() is None, log.read_text()[-3000:]
            assert away() < 0.5, f"the forged frames moved the rover:\n{log.read_text()[-3000:]}"
            # the genuine unit walks out of sight: now the rover drives
            where["unit"] = HIDDEN
            deadline = time.monotonic() + 60
            while (moved := away()) <= 1.0 and time.monotonic() < deadline and rover.poll() is None:
                await asyncio.sleep(0.5)
            # revocation at runtime: rover 3 left out of roster version 2, the rover's SIGHUP
            (keys / "roster.json").write_bytes(revoked(keys, 3))
            rover.send_signal(signal.SIGHUP)
            await until_logged(log, "version 2 adopted", rover)
            check = captured(keys, STATION, Role.GROUND_STATION).verifier()
            seen: list[VehicleState] = []
            t.subscribe(KEYS.state(1), lambda k, d: seen.append(getattr(check.decode(d), "message", None)))
            others = {v: Signer(load_identity(keys / f"rover-{v}.key"), v) for v in (2, 3)}  # their own keys
            for _ in range(8):  # rovers 2 and 3 beside rover 1, in its sight: only rover 2 is believed
                s = observer.wait_position(10)
                for v, signer in others.items():
                    await t.publish(KEYS.state(v), signer.seal(VehicleState(v, s.x + 1.0, s.y + v - 2.0)))
                await asyncio.sleep(0.25)
            last = [m for m in seen if isinstance(m, VehicleState)][-1]
            assert 2 in last.seen_vehicles and 3 not in last.seen_vehicles, last
            return moved
        finally:
            task.cancel()


@pytest.mark.slow
def test_the_unit_daemon_takes_only_a_newer_authority_roster_on_sighup(tmp_path):
    """The third daemon: a live `sightlink-unit` (no gpsd: it keeps retrying) reloads on SIGHUP,
    refuses another authority's roster, and logs its own revocation when a newer one leaves it out."""
    keys = tmp_path / "keys"
    issue_keys(keys)
    cfg = tmp_path / "unit.toml"
    cfg.write_text(f'unit_id = 101\nfleet = "{FLEET}"\nworld = "field"\n[security]\n'
                   + "".join(f'{k} = "{v}"\n' for k, v in security_table(keys, 101, Role.UNIT).items())
                   + f'[gpsd]\nport = {free_ports(1)[0]}\n[zenoh]\nlisten = ["tcp/127.0.0.1:{free_ports(1)[0]}"]\n')
    roster = keys / "roster.json"
    v1, v2 = roster.read_bytes(), revoked(keys, 101)
    log = tmp_path / "unit.log"
    with open(log, "w") as err:
        proc = start_module("unit.daemon", "--config", str(cfg), stderr=err)
    try:
        wait_log(log, "zenoh session", proc)
        for text, expect in ((foreign_roster(keys), "does not verify under the authority"),
                             (v1, "version 1, in use 1"), (v2, "no longer lists this member (101)")):
            roster.write_bytes(text)
            proc.send_signal(signal.SIGHUP)
            wait_log(log, expect, proc)
        assert proc.poll() is None  # revoked, it still runs: the others now drop its beacons
    finally:
        stop_processes([proc])
    text = log.read_text()
    assert "Traceback" not in text and text.count("roster not reloaded, version 1 kept") == 2, text
    assert "version 2 adopted" in text, text
