"""The attacks of issue 20, each against live processes over Zenoh on loopback.

The fleet's identities come from `sightlink-gs fleet keys`. The attacker is this test's own
Zenoh session holding exactly what one captured member keeps on disk (its identity file,
the roster, the authority's public key); the victim is a real `sightlink-gs serve` process,
asked for its picture through `sightlink-gs fleet status --via-service` (itself a process).
Each test would fail on the one-fleet-key design: there a captured rover held the key that
signed every beacon, award and status answer.
"""

from __future__ import annotations

import asyncio
import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from comms import codec
from comms.auth import Credentials, Role, Signer, load_identity, now_ms, security_table
from comms.messages import AuctionAward, AuctionCall, AwardKind, UnitBeacon
from comms.station import seal_json
from comms.transport import FleetKeys, Reply
from comms.zenoh_transport import ZenohSettings, ZenohTransport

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


@pytest.fixture
def fleet(tmp_path):
    """Issued identities, a running ground-station service, and the attacker's session port."""
    keys = tmp_path / "keys"
    out = cli("fleet", "keys", "--fleet", FLEET, "--rovers", "1,2,3", "--units", "101,102", "--out", str(keys))
    assert out.returncode == 0, out.stderr
    (tmp_path / "world.geojson").write_text(json.dumps(world_json()))
    hub, gs_port = free_ports(2)
    sec = security_table(keys, STATION, Role.GROUND_STATION)
    cfg = tmp_path / "gs.toml"
    cfg.write_text(f'fleet = "{FLEET}"\nstation_id = {STATION}\nworld = "world.geojson"\n[security]\n'
                   + "".join(f'{k} = "{v}"\n' for k, v in sec.items())
                   + f"[roster]\nvehicles = {list(VEHICLES)}\nunits = {list(UNITS)}\n"
                   f'[zenoh]\nlisten = ["tcp/127.0.0.1:{gs_port}"]\nconnect = ["tcp/127.0.0.1:{hub}"]\n'
                   "[limits]\nhold_off_s = 1000\nmin_interval_s = 1.0\n")
    proc = start_module("groundstation.cli", "serve", "--config", str(cfg))
    yield keys, (hub, gs_port), cfg
    for err in stop_processes([proc]):
        assert "Traceback" not in err, err


def status(keys: Path, ports: tuple[int, int], station: int = STATION) -> subprocess.CompletedProcess:
    sec = security_table(keys, STATION, Role.GROUND_STATION)
    return cli("fleet", "status", "--via-service", "--station", str(station), "--json", "--fleet", FLEET,
               "--identity-file", sec["identity_file"], "--roster-file", sec["roster_file"],
               "--authority-file", sec["authority_file"], "--listen", f"tcp/127.0.0.1:{free_ports(1)[0]}",
               "--connect", ",".join(f"tcp/127.0.0.1:{p}" for p in ports))


def picture(keys: Path, ports: tuple[int, int], until=lambda p: True, timeout: float = 20.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        out = status(keys, ports)
        if out.returncode == 0:
            p = json.loads(out.stdout)
            if until(p) or time.monotonic() > deadline:
                return p
        elif time.monotonic() > deadline:
            raise AssertionError(out.stderr)
        time.sleep(0.3)


def captured(keys: Path, member: int, role: Role) -> Credentials:
    """What the attacker holds: one member's files, nothing else."""
    return Credentials.from_files(member, **security_table(keys, member, role))


def raw_frame(signer_key, sender: int, code: int, body: bytes, ts: int | None = None, seq: int = 1) -> bytes:
    """A frame with any body, signed with `signer_key` (the encoder would refuse absurd values)."""
    head = codec.HEADER.pack(codec.FORMAT_VERSION, code, sender, seq, (ts or now_ms()).to_bytes(6, "little"))
    return head + body + signer_key.sign(head + body)


async def attacker(ports: tuple[int, int], act) -> None:
    transport = ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{ports[0]}",)))
    async with transport:
        deadline = time.monotonic() + 10
        while not transport.connected() and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        await asyncio.sleep(1.5)  # the service's subscriptions reach this session
        await act(transport)


def test_a_captured_rover_cannot_forge_unit_beacons_nor_flood_the_replay_memory(fleet):
    keys, hub, _ = fleet
    rover = captured(keys, 3, Role.ROVER)
    unit = captured(keys, 101, Role.UNIT)

    async def act(t):
        own = rover.signer()
        as_unit = Signer(rover.key, 101)  # the rover's key under the unit's id
        for k in range(300):
            await t.publish(KEYS.beacon(101), own.seal(UnitBeacon(101, 90.0, 10.0, 1)))  # a rover speaking for a unit
            await t.publish(KEYS.beacon(101), as_unit.seal(UnitBeacon(101, 90.0, 10.0, 1),
                                                           timestamp_ms=now_ms() + 29_000 + k))
        # the captured unit itself floods future stamps: dropped before the memory
        flood = unit.signer()
        for k in range(300):
            await t.publish(KEYS.beacon(101), flood.seal(UnitBeacon(101, 80.0, 80.0, 1),
                                                         timestamp_ms=now_ms() + 29_000 + k))
        await asyncio.sleep(0.5)
        # the genuine unit's beacons (a fresh process: its sequence starts over) are still heard
        genuine = Signer(load_identity(keys / "unit-101.key"), 101)
        for _ in range(5):
            await t.publish(KEYS.beacon(101), genuine.seal(UnitBeacon(101, 20.0, 85.0, 1)))
            await asyncio.sleep(0.2)

    asyncio.run(attacker(hub, act))
    p = picture(keys, hub, lambda p: p["units"])
    assert [(u["unit_id"], u["x"], u["y"]) for u in p["units"]] == [(101, 20.0, 85.0)]
    drops = p["drops"]
    assert drops.get("beacon: not permitted", 0) >= 250 and drops.get("beacon: bad signature", 0) >= 250, drops
    assert drops.get("beacon: future", 0) >= 250, drops


def test_a_forged_ground_station_award_moves_nobody(fleet):
    keys, hub, _ = fleet
    rover = captured(keys, 3, Role.ROVER)

    async def act(t):
        s = rover.signer()
        as_one = Signer(rover.key, 1)  # posing as auctioneer 1
        await t.publish(KEYS.auction_news(1), as_one.seal(AuctionCall(1, 7, 101, 0, 1500)))
        await t.publish(KEYS.auction_news(1), as_one.seal(AuctionAward(1, 7, 101, AwardKind.GROUND_STATION)))
        # as itself, for an auction of rover 1, and for an event it never called
        await t.publish(KEYS.auction_news(3), s.seal(AuctionAward(1, 7, 101, AwardKind.GROUND_STATION)))
        await t.publish(KEYS.auction_news(3), s.seal(AuctionAward(3, 9, 101, AwardKind.GROUND_STATION)))
        await asyncio.sleep(1.0)

    asyncio.run(attacker(hub, act))
    time.sleep(2.0)  # min_interval_s is 1 s: a decision would have come by now
    p = picture(keys, hub)
    assert p["decisions"] == 0, p["recent_decisions"]
    drops = p["drops"]
    assert drops.get("auction: bad signature", 0) == 2, drops
    assert drops.get("auction: not permitted", 0) == 1 and drops.get("auction: award for an event never called") == 1


def test_absurd_values_are_dropped(fleet):
    keys, hub, _ = fleet
    rover = captured(keys, 3, Role.ROVER)
    unit = captured(keys, 101, Role.UNIT)

    async def act(t):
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
        await asyncio.sleep(1.0)

    asyncio.run(attacker(hub, act))
    p = picture(keys, hub)
    drops = p["drops"]
    assert drops.get("auction: bad bytes", 0) == 3, drops
    assert drops.get("auction: out of range", 0) == 1 and drops.get("beacon: bad bytes", 0) == 1, drops
    assert drops.get("beacon: out of range", 0) == 1 and p["units"] == [], p
    assert p["missing_since_s"] == {} and p["decisions"] == 0


def test_a_spoofed_status_answer_is_refused(fleet):
    keys, hub, _ = fleet
    rover = captured(keys, 3, Role.ROVER)
    fake = {"fleet": FLEET, "station_id": STATION + 1, "uptime_s": 1, "vehicles": [], "units": [], "decisions": 0,
            "validity": None}

    async def act(t):
        signer = rover.signer()

        async def answer(key: str, nonce: bytes) -> Reply:
            return Reply(seal_json(signer, fake, nonce))

        t.serve(KEYS.gs_status(STATION + 1), answer)
        loop = asyncio.get_running_loop()
        out = await loop.run_in_executor(None, status, keys, hub, STATION + 1)
        assert out.returncode == 2, out.stdout
        assert "member 3 is no ground_station" in out.stderr or "not by 65281" in out.stderr, out.stderr
        assert out.stderr.count("\n") == 1

    asyncio.run(attacker(hub, act))
